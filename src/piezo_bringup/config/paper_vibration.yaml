# Vibration model of the paper, eq. 8, exactly as printed (zeros and poles in rad/s,
# k0 = -0.017996). With these rounded zeros and poles the printed k0 gives a DC gain of
# 0.0486, yet the hysteresis-compensated plant maps metres to metres (DC gain 1), so the
# code divides by G(0) (normalise_dc: true) - see piezo_compensation/models.py.
vibration_model:
  zeros_rad_s: [[121400.0, 0.0], [10555.0, 4222.0], [10555.0, -4222.0],
                [-547.5, 12510.0], [-547.5, -12510.0]]
  poles_rad_s: [[-62080.0, 0.0], [-8500.0, 5749.0], [-8500.0, -5749.0],
                [-502.5, 11792.0], [-502.5, -11792.0]]
  gain: -0.017996
  normalise_dc: true
  delay_s: 0.0
