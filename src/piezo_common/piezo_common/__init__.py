"""What every package of the stack shares, below all of them: the voltage limits and the
output limiter, the controller-state flag bits, loop timing; and in ``ros``, the QoS
profiles, parameter declaration, diagnostics and the node runner. numpy and rclpy only:
no scipy, no python-control, no other package of ours."""
