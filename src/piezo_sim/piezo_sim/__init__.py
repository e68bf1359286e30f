"""Simulated piezo stage: the plant model (no rclpy) and the lockstep simulator node."""
