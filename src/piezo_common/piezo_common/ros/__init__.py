"""The ROS side shared by every node: QoS, parameters, diagnostics, the runner."""
