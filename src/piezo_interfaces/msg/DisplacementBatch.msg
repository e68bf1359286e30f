# Consecutive displacement samples of the fast loop (one message per batch, not per sample).
std_msgs/Header header       # stamp = time of the first sample
uint64 first_sample_index    # sample_index of the first sample; the others follow by 1 [-]
float64 period_s             # sample period [s]
float64[] position_m         # measured displacement [m]
float64[] sensor_voltage_v   # raw ADC reading [V]
uint8[] adc_saturated        # 1: the ADC code was at a rail
