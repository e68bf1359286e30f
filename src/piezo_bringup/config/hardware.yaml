# Real stage: lifecycle driver on a Linux IIO DAC/ADC + compensation on the wall clock, the
# fast loop (read ADC -> control -> write DAC) in a process of its own under SCHED_FIFO, the
# nodes publishing every sample in batches (docs/guide.md "The fast loop").
# rate_hz 10000: the highest rate that meets `make bench`'s target on the 2-core development
# VM (missed ticks within 2x a bare sleep-and-spin loop's at the same priority, no recorded
# sample lost, one command per sample, on the fake and the simulated backends; docs/
# measurements.md) and holds under load: beside two busy-loop processes, `run_hardware -p
# backend:=sim` ran 658 s with identify_stage --load during it: 0 faults, 0 of 6 247 279
# samples lost (2026-12-20). 20 kHz does not fit there: a timer sleep costs that VM ~21 us
# of CPU, so the loop used 88 % of a CPU with the plant in it and is refused (above 75 %).
# The loop measures its CPU share during its first 0.3 s and refuses a rate it cannot hold,
# with the figures and a rate that fits: on your machine run `make bench` or try
# `-p rate_hz:=...` and read the driver's log. The notch (the 1.88 kHz resonance) is on.
# watchdog.timeout_s 0.5: in the fast loop the compensation node checks from a non-real-time
# process that samples keep coming; the machine (a VM) stalls a busy process for up to
# ~100 ms under load, which 0.05 s counted as a lost stream.
# The hysteresis and PI values are the node defaults (the simulated stage's): identify yours
# with the graph running, `ros2 run piezo_bringup identify_stage --out my_stage --load`
# (docs/guide.md "Identifying your own stage"); then start with
# `ros2 launch piezo_bringup hardware.launch.py stage_file:=my_stage/stage.yaml`, or a second
# `run_hardware --params-file my_stage/stage.yaml` (later files override), or load it into a
# running node with `ros2 param load /compensation my_stage/stage.yaml`. The driver refuses to
# activate when its rate_hz and the compensation node's differ.
/**/driver:
  ros__parameters:
    backend: iio
    iio.device_path: /sys/bus/iio/devices/iio:device0
    iio.dac_channel: 0
    iio.adc_channel: 0
    rate_hz: 10000.0
    fast_loop.enabled: true      # read -> control -> write in one loop, no middleware inside
    fast_loop.process: true      # ... in a process of its own (its own GIL)
    dac.bits: 16
    dac.full_scale_v: 10.0
    amplifier.gain: 15.0
    adc.bits: 16
    adc.full_scale_v: 10.0
    sensor.gain_m_per_v: 7.5e-06
    safe_voltage_v: 0.0
    watchdog.timeout_s: 0.5
    limits.voltage_min_v: 0.0
    limits.voltage_max_v: 150.0
    limits.slew_rate_v_per_s: 200000.0
/**/compensation:
  ros__parameters:
    use_sim_time: false
    rate_hz: 10000.0
    fast_loop.enabled: true      # stepped by the driver's fast loop (run_hardware, launch)
    watchdog.timeout_s: 0.5
    feedforward.enabled: true
    notch.enabled: true
    feedback.enabled: true
    limits.voltage_min_v: 0.0
    limits.voltage_max_v: 150.0
    limits.slew_rate_v_per_s: 200000.0
