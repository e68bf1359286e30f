# Desired stage displacement. A zero header stamp (the `ros2 topic pub` default)
# means "now"; see README "Setpoint stamps" for the staleness rule.
std_msgs/Header header
float64 position_m    # desired displacement [m], 0 = stage retracted
