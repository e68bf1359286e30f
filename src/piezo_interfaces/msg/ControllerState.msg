# Everything the compensation node computed for one sample.
std_msgs/Header header       # stamp = time of the displacement sample used
uint64 sample_index          # k of that displacement sample [-]
uint32 run_id                # id of the trajectory run in progress, 0 = setpoint topic [-]
float64 reference_m          # reference y_d [m] (of a learning run: the desired trajectory)
float64 measured_m           # measured displacement y [m]
float64 error_m              # y_d - y [m]
float64 learned_m            # learned correction added to y_d for the PI (learning runs) [m]
float64 pi_output_m          # PI output (position units, before the notch) [m]
float64 notch_output_m       # notch output = input of the inverse P-I model [m]
float64 voltage_v            # voltage sent to command_voltage [V]
bool open_loop               # voltage came from an open-loop voltage waveform
bool voltage_saturated       # the voltage clamp was active
bool slew_limited            # the slew-rate limit was active
bool position_limited        # the reference was clamped to limits.position_*
bool fault                   # latched fault: output ramps to the safe voltage
string fault_reason          # empty unless fault
