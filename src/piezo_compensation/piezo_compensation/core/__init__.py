"""Numerical core of the stage controller: numpy, scipy and python-control, never rclpy.

One concept per module: ``hysteresis`` (modified Prandtl-Ishlinskii model, eq. 1-3),
``identification`` and ``pso`` (direct-inverse fits, eq. 4-5), ``vibration_id`` and
``models`` (eq. 8 style vibration models), ``notch`` (eq. 7, 9), ``pi_controller``
(eq. 10-11), ``limits`` (clamp, slew, NaN guard), ``chain`` (one control sample),
``control_loop`` (the chain with its reference source, supervision and counters),
``supervision`` (fault detectors), ``design`` (margins, bandwidth, tuning), ``feedforward``
(2-DOF stable inverse), ``metrics`` (eq. 4-6, 12), ``trajectories`` (reference waveforms),
``parameters`` (the node's parameter table and its validation), ``timing`` (fixed-rate
schedule and timing percentiles).

Importing this package imports nothing: ``core.limits`` and ``core.timing`` are light
enough for the driver (stdlib and numpy only).
"""
