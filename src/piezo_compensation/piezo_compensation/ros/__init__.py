"""The ROS 2 layer shared by every node and executable of the stage.

``qos`` (the one QoS factory), ``params`` (parameter declaration through rclpy's public
API), ``diagnostics`` (``/diagnostics`` arrays, rate meters, incompatible-QoS watch) and
``runner`` (init, signals, spin). The driver and the simulator use this layer and
``core.limits`` / ``core.timing`` only: importing it never imports scipy or python-control.
"""
