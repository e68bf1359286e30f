"""Lifecycle driver of the amplifier DAC and the strain-gauge ADC: ``driver_core`` (no rclpy),
``backends`` (iio sysfs, fake), ``calibration`` (volts <-> codes) and ``driver_node``."""
