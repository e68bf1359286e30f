# Simulated stage (docs/design.md §4, §6): sim + compensation in lockstep on /clock at 20 kHz.
# The compensation coefficients below are the node defaults (the paper's §3.2 model scaled
# to our stage); `make demo` identifies its own and writes them to results/params/.
/**/sim:
  ros__parameters:
    use_sim_time: false          # the sim owns /clock
    rate_hz: 20000.0             # [Hz] the paper's sampling rate (its §4)
    lockstep: true               # one plant sample per command: the run does not depend on load
    seed: 1                      # sensor noise seed (a run repeats exactly)
/**/compensation:
  ros__parameters:
    use_sim_time: true           # the sim's /clock
    rate_hz: 20000.0             # [Hz] must equal the sim's
    lockstep: true               # step once per displacement sample, answer each one
    feedforward.enabled: true    # the inverse P-I (hysteresis compensation)
    notch.enabled: true          # the notch at the stage's main resonance
    feedback.enabled: true       # the PI (creep and what the model misses)
