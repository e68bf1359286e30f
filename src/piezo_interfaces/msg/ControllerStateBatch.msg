# Consecutive ControllerState samples of the fast loop (fields as in ControllerState; the
# booleans packed into flags, so a batch is set from arrays without a per-element check).
std_msgs/Header header       # stamp = time of the first sample
uint64 first_sample_index    # sample_index of the first sample [-]
float64 period_s             # sample period [s]
uint32[] run_id
float64[] reference_m
float64[] measured_m
float64[] error_m
float64[] learned_m
float64[] pi_output_m
float64[] notch_output_m
float64[] voltage_v
uint8[] flags                # per sample, the ControllerState booleans as bits:
uint8 OPEN_LOOP=1
uint8 VOLTAGE_SATURATED=2
uint8 SLEW_LIMITED=4
uint8 POSITION_LIMITED=8
uint8 FAULT=16
