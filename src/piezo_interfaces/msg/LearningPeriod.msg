# One finished period of a learning run (iterative learning control).
std_msgs/Header header       # stamp = time of the period's last sample
uint32 run_id                # the run (StartTrajectory.run_id) [-]
uint32 period                # 0-based period of the run [-]
float64 erms_m               # RMS tracking error of the period [m]
float64 erms_pct             # the same over the range of the reference (eq. 12) [%]
bool updated                 # the table was updated from this period
string state                 # learning | replay | frozen: <why> | discarded: <why>
