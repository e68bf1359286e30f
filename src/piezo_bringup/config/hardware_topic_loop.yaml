# The slow path: driver and compensation as two processes, one middleware round trip per
# sample (driver -> displacement -> compensation -> command_voltage -> driver), where the two
# cannot share a process: `ros2 launch piezo_bringup hardware.launch.py topic_loop:=true`.
# hardware.yaml (the fast loop) is the default; rates measured in docs/measurements.md.
/**/driver:
  ros__parameters:
    backend: iio
    iio.device_path: /sys/bus/iio/devices/iio:device0
    iio.dac_channel: 0
    iio.adc_channel: 0
    rate_hz: 1000.0              # [Hz] the highest rate under 1 % missed samples through the round trip (bench_hardware_rate --topic-loop)
    dac.bits: 16
    dac.full_scale_v: 10.0
    amplifier.gain: 15.0
    adc.bits: 16
    adc.full_scale_v: 10.0
    sensor.gain_m_per_v: 7.5e-06
    safe_voltage_v: 0.0
    watchdog.timeout_s: 0.5      # [s] a viewer that starts stalls delivery ~0.3 s: shorter would fault on it
    limits.voltage_min_v: 0.0    # [V]
    limits.voltage_max_v: 150.0  # [V]
    limits.slew_rate_v_per_s: 200000.0   # [V/s]
/**/compensation:
  ros__parameters:
    use_sim_time: false
    rate_hz: 1000.0
    lockstep: true               # one step per displacement sample: the driver is the clock
    watchdog.timeout_s: 0.5
    feedforward.enabled: true
    notch.enabled: false         # the 1.88 kHz resonance is beyond Nyquist below 4.2 kHz
    notch.f0_hz: 400.0           # placeholder, unused while notch.enabled is false
    feedback.enabled: true
    limits.voltage_min_v: 0.0
    limits.voltage_max_v: 150.0
    limits.slew_rate_v_per_s: 200000.0
