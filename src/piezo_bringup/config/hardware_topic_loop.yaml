# The slow path: driver and compensation as two processes, one middleware round trip per
# sample (driver -> displacement -> compensation -> command_voltage -> driver), for setups
# where the two cannot share a process. `ros2 launch piezo_bringup hardware.launch.py
# topic_loop:=true` uses this file; hardware.yaml (the fast loop) is the default.
# rate_hz 1000: the highest rate at which this round trip kept < 1 % missed samples on the
# 2-core development machine (benchmarks/bench_hardware_rate.py --topic-loop: 1000 Hz
# 0.06-0.80 %, 2000 Hz 0.40-2.77 % missed, depending on other load). Below 4.2 kHz the
# 1.88 kHz resonance is beyond Nyquist: the notch cannot be realised and stays off
# (notch.f0_hz must still be < 0.45 rate_hz to validate, so it holds a placeholder).
# watchdog.timeout_s 0.5 (hardware.yaml: 0.05): a viewer that starts can stall a reader's
# delivery for ~0.3 s inside the middleware (measured 334-335 ms, with shared memory and with
# UDP alike); a watchdog shorter than that turns someone looking at a topic into a fault.
# A dead compensation node is caught within 0.5 s; meanwhile the DAC holds its last
# (limited) value.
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
    watchdog.timeout_s: 0.5
    limits.voltage_min_v: 0.0
    limits.voltage_max_v: 150.0
    limits.slew_rate_v_per_s: 200000.0
/**/compensation:
  ros__parameters:
    use_sim_time: false
    rate_hz: 1000.0
    lockstep: true               # one step per displacement sample: the driver is the clock
    watchdog.timeout_s: 0.5
    feedforward.enabled: true
    notch.enabled: false
    notch.f0_hz: 400.0           # placeholder, unused while notch.enabled is false
    feedback.enabled: true
    limits.voltage_min_v: 0.0
    limits.voltage_max_v: 150.0
    limits.slew_rate_v_per_s: 200000.0
