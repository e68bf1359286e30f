"""The stage controller: ``core`` (numerics, no rclpy), ``ros`` (the ROS 2 layer shared by
every node), ``tools`` (identification and design executables, bag and parameter-file I/O)
and ``compensation_node`` (a thin adapter around ``core.control_loop.ControlLoop``)."""
