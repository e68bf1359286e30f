# Real stage: lifecycle driver on a Linux IIO DAC/ADC + compensation on the wall clock.
# rate_hz 1000: the highest rate at which driver + compensation in one process kept < 1 %
# missed samples in every run on the 2-core development machine
# (benchmarks/bench_hardware_rate.py: 1000 Hz 0.06-0.80 %, 2000 Hz 0.40-2.77 %, 3000 Hz
# 0.62-2.03 % missed, depending on other load). Re-run the benchmark on your machine.
# Below 4.2 kHz the 1.88 kHz resonance is beyond Nyquist: the notch cannot be realised there
# and stays off (notch.f0_hz must still be < 0.45 rate_hz to validate, so it holds a
# placeholder). The hysteresis and PI values below are the simulated stage's: identify yours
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
    rate_hz: 1000.0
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
    rate_hz: 1000.0
    lockstep: true               # one step per displacement sample: the driver is the clock
    watchdog.timeout_s: 0.05
    feedforward.enabled: true
    notch.enabled: false
    notch.f0_hz: 400.0           # placeholder, unused while notch.enabled is false
    feedback.enabled: true
    limits.voltage_min_v: 0.0
    limits.voltage_max_v: 150.0
    limits.slew_rate_v_per_s: 200000.0
