# Consecutive piezo voltages written to the DAC by the fast loop, one per sample.
std_msgs/Header header       # stamp = time of the first sample
uint64 first_sample_index    # sample_index of the first sample [-]
float64 period_s             # sample period [s]
float64[] voltage_v          # piezo (amplifier output) voltage written [V]
