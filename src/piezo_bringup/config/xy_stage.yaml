# A two-axis stage in lockstep (xy_stage.launch.py, run_graph --axes x,y): the stage node
# (/stage/compensation) and its axis nodes (/stage/x/compensation, /stage/y/compensation)
# all match /**/compensation; each axis' identified coefficients go under /**/<axis>/compensation.
/**/compensation:
  ros__parameters:
    use_sim_time: true           # the sim's /clock
    axes: ['x', 'y']             # the stage node's axes (read-only; quoted: YAML reads y as a bool)
    rate_hz: 20000.0             # [Hz] every axis; the sim's rate_hz must match
    lockstep: true               # step once per displacement sample, answer each one
    feedforward.enabled: true    # the inverse P-I of each axis
    notch.enabled: true          # each axis' notch (its f0 from that axis' identification)
    feedback.enabled: true       # each axis' PI
