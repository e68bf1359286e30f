# Piezo (amplifier output) voltage commanded for one control sample.
# header.stamp = time of the displacement sample the command was computed from.
std_msgs/Header header
uint64 sample_index   # index k of that displacement sample [-]
float64 voltage_v     # piezo voltage, after clamp and slew limit [V]
