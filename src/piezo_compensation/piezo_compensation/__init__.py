"""Numerical core of the piezo stage controller (numpy/scipy/python-control, never rclpy).

Modules, one concept each: ``hysteresis`` (modified Prandtl-Ishlinskii model, eq. 1-3),
``identification`` and ``pso`` (direct-inverse fits, eq. 4-5), ``vibration_id`` (eq. 8 style
models from white-noise records), ``notch`` (eq. 7, 9), ``pi_controller`` (eq. 10-11),
``limits`` (clamp, slew, NaN guard), ``chain`` (one control sample), ``design`` (margins,
bandwidth, tuning), ``metrics`` (eq. 4-6, 12), ``trajectories`` (reference waveforms).
The ROS node (``compensation_node``) is a thin adapter around these.
"""
