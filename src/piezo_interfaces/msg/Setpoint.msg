# Desired stage displacement. A zero header stamp (the `ros2 topic pub` default) means
# "now"; any other stamp further than the node's setpoint.max_age_s from its clock (past or
# future) is rejected (docs/guide.md "Safety rules implemented in the compensation node").
std_msgs/Header header
float64 position_m    # desired displacement [m], 0 = stage retracted
