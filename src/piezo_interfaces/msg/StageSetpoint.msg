# Desired displacement of every axis of a stage, applied to all of them in one sample (all
# or nothing: an unknown axis, a missing one or a bad position moves no axis). A zero header
# stamp (the `ros2 topic pub` default) means "now".
std_msgs/Header header
string[] axes         # every axis of the stage once, e.g. [x, y]
float64[] positions_m # desired displacement per axis, in the order of axes [m]
