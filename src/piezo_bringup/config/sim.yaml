# Simulated stage (docs/design.md §4, §6): sim + compensation in lockstep on /clock at 20 kHz.
# The compensation coefficients below are the node defaults (the paper's §3.2 model scaled
# to our stage); `make demo` identifies its own and writes them to results/params/.
/**/sim:
  ros__parameters:
    use_sim_time: false          # the sim owns /clock
    rate_hz: 20000.0
    lockstep: true
    seed: 1
/**/compensation:
  ros__parameters:
    use_sim_time: true
    rate_hz: 20000.0
    lockstep: true
    feedforward.enabled: true
    notch.enabled: true
    feedback.enabled: true
