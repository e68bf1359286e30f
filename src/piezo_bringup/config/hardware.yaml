# Real stage: lifecycle driver on a Linux IIO DAC/ADC + compensation on the wall clock, the
# fast loop (read ADC -> control -> write DAC) in a process of its own under SCHED_FIFO, the
# nodes publishing every sample in batches (README "The fast loop").
# rate_hz 5000: the highest rate whose tick fits on the 2-core development machine with the
# simulated plant in the loop (backend sim): the loop measures its CPU share during its first
# 0.3 s and refuses a rate above 75 % of a CPU (a SCHED_FIFO loop above the kernel's 95 %
# budget is stopped for ~50 ms). Measured there (docs/measurements.md, `make bench`): the
# tick costs 60-110 us with the plant, 50-55 us on the fake backend, so 10 kHz used 70-97 %
# of a CPU and was refused or faulted, 5 kHz 45-70 %. The refusal names the highest rate
# that fits your machine's tick: run `make bench` or try `-p rate_hz:=...` and read the
# driver's log. The notch (the 1.88 kHz resonance) is on: at 5 kHz it lies below 0.45 rate_hz.
# watchdog.timeout_s 0.5: in the fast loop the compensation node checks from a non-real-time
# process that samples keep coming; the machine (a VM) stalls a busy process for up to
# ~100 ms under load, which 0.05 s counted as a lost stream.
# The hysteresis and PI values are the node defaults (the simulated stage's): identify yours
# with the graph running, `ros2 run piezo_bringup identify_stage --out my_stage --load`
# (README "Identifying your own stage"); then start with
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
    rate_hz: 5000.0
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
    rate_hz: 5000.0
    fast_loop.enabled: true      # stepped by the driver's fast loop (run_hardware, launch)
    watchdog.timeout_s: 0.5
    feedforward.enabled: true
    notch.enabled: true
    feedback.enabled: true
    limits.voltage_min_v: 0.0
    limits.voltage_max_v: 150.0
    limits.slew_rate_v_per_s: 200000.0
