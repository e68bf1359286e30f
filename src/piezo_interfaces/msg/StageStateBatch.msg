# Consecutive samples of every axis of a stage, all axes on the same sample indices: axis
# axes[a]'s value of sample first_sample_index + i is at [a * samples_per_axis + i].
std_msgs/Header header        # stamp = time of the first sample
uint64 first_sample_index     # sample_index of the first sample [-]
float64 period_s              # sample period [s]
string[] axes
uint32 samples_per_axis
uint32[] run_id
float64[] reference_m
float64[] measured_m
float64[] error_m
float64[] voltage_v
uint8[] flags                 # per sample, ControllerStateBatch's bits
