# One strain-gauge sample. header.stamp = sample time t_k.
std_msgs/Header header
uint64 sample_index      # k, counting from 0 at start-up [-]
float64 position_m       # measured displacement [m]
float64 sensor_voltage_v # raw sensor (ADC input) voltage [V]
bool adc_saturated       # ADC code at 0 or full scale
