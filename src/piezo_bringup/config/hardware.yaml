# Real stage: lifecycle driver on a Linux IIO DAC/ADC + compensation on the wall clock, the
# fast loop (read ADC -> control -> write DAC) in a process of its own under SCHED_FIFO, the
# nodes publishing every sample in batches (README "The fast loop").
# rate_hz 10000: the highest rate at which `make bench` (benchmarks/bench_hardware_rate.py,
# batch topics recorded by another process) kept < 0.1 % missed samples on the 2-core
# development machine: 10 kHz, fake backend 0.029-0.067 % (60 s), iio on tmpfs 0.046-0.064 %
# (10-20 s), sim 0.077-0.10 % (10-30 s) but 0.115-0.165 % over 60 s (its plant costs 15 us a
# sample); at 20 kHz fake 0.17-0.33 %, iio 0.11-0.13 %, sim 4.4-6.7 %.
# Re-run the benchmark on your machine. The notch (the 1.88 kHz resonance) is on: at 10 kHz
# it lies below 0.45 rate_hz. The hysteresis and PI values are the node defaults (the
# simulated stage's): identify yours with the graph running,
# `ros2 run piezo_bringup identify_stage --out my_stage --load`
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
    watchdog.timeout_s: 0.05
    limits.voltage_min_v: 0.0
    limits.voltage_max_v: 150.0
    limits.slew_rate_v_per_s: 200000.0
/**/compensation:
  ros__parameters:
    use_sim_time: false
    rate_hz: 10000.0
    fast_loop.enabled: true      # stepped by the driver's fast loop (run_hardware, launch)
    watchdog.timeout_s: 0.05
    feedforward.enabled: true
    notch.enabled: true
    feedback.enabled: true
    limits.voltage_min_v: 0.0
    limits.voltage_max_v: 150.0
    limits.slew_rate_v_per_s: 200000.0
