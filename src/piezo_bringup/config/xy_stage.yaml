# A two-axis stage in lockstep (xy_stage.launch.py, run_graph --axes x,y): the stage node
# (/stage/compensation) and its axis nodes (/stage/x/compensation, /stage/y/compensation)
# all match /**/compensation; each axis' identified coefficients go under /**/<axis>/compensation.
/**/compensation:
  ros__parameters:
    use_sim_time: true
    axes: ['x', 'y']             # the stage node's axes (read-only; quoted: YAML reads y as a bool)
    rate_hz: 20000.0             # [Hz] every axis; the sim's rate_hz must match
    lockstep: true
    feedforward.enabled: true
    notch.enabled: true
    feedback.enabled: true
