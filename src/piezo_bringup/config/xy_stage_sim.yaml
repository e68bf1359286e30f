# A simulated XY flexure stage (piezo_sim.stage_plant): per axis the sim's plant parameters,
# shared or under the axis' name; the coupling rows are the axis that sees the motion.
/**/sim:
  ros__parameters:
    axes: ['x', 'y']                     # the stage's axes, one plant each (quoted: YAML reads y as a bool)
    rate_hz: 20000.0                     # [Hz] must equal the compensation's
    x.seed: 1                            # sensor noise seed of x
    y.seed: 2                            # sensor noise seed of y
    y.vibration.frequency_scale: 0.8     # y carries x: its modes 20 % lower (main one 1502 Hz)
    y.hysteresis.width: 0.24             # [-] y's loops a little wider than x's (0.22)
    y.hysteresis.quadratic: 0.25         # [-] and less asymmetric (x: 0.28)
    # static coupling [-]: x sees 1.5 % of y's motion, y sees 2.2 % of x's
    coupling.static: [0.0, 0.015, 0.022, 0.0]
    # dynamic coupling [-]: peak share of the other axis' motion at that axis' main resonance
    coupling.dynamic: [0.0, 0.03, 0.05, 0.0]
