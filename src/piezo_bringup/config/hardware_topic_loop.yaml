# The slow path: driver and compensation as two processes, one middleware round trip per
# sample (driver -> displacement -> compensation -> command_voltage -> driver), where the two
# cannot share a process: `ros2 launch piezo_bringup hardware.launch.py topic_loop:=true`.
# hardware.yaml (the fast loop) is the default; rates measured in docs/measurements.md.
/**/driver:
  ros__parameters:
    backend: iio                 # fake | sim | iio | a backend entry point (docs/guide.md)
    iio.device_path: /sys/bus/iio/devices/iio:device0   # the DAC's and ADC's IIO device
    iio.dac_channel: 0           # out_voltage<N>_raw
    iio.adc_channel: 0           # in_voltage<N>_raw
    rate_hz: 1000.0              # [Hz] the highest rate under 1 % missed samples through the round trip (bench_hardware_rate --topic-loop)
    dac.bits: 16                 # the DAC's resolution
    dac.full_scale_v: 10.0       # [V] DAC output at full scale
    amplifier.gain: 15.0         # [V/V] piezo volts per DAC volt (10 V -> 150 V)
    adc.bits: 16                 # the ADC's resolution
    adc.full_scale_v: 10.0       # [V] ADC input at full scale
    sensor.gain_m_per_v: 7.5e-06 # [m/V] strain gauge: 75 um over the ADC's 10 V
    safe_voltage_v: 0.0          # [V] where a fault, a deactivate or an exit ramps to
    watchdog.timeout_s: 0.5      # [s] a viewer that starts stalls delivery ~0.3 s: shorter would fault on it
    limits.voltage_min_v: 0.0    # [V]
    limits.voltage_max_v: 150.0  # [V]
    limits.slew_rate_v_per_s: 200000.0   # [V/s]
/**/compensation:
  ros__parameters:
    use_sim_time: false          # wall clock: the hardware is the clock
    rate_hz: 1000.0              # [Hz] must equal the driver's
    lockstep: true               # one step per displacement sample: the driver is the clock
    watchdog.timeout_s: 0.5      # [s] no displacement for this long: fault (as the driver's)
    feedforward.enabled: true    # the inverse P-I (hysteresis compensation)
    notch.enabled: false         # the 1.88 kHz resonance is beyond Nyquist below 4.2 kHz
    notch.f0_hz: 400.0           # placeholder, unused while notch.enabled is false
    feedback.enabled: true       # the PI (creep and what the model misses)
    limits.voltage_min_v: 0.0    # [V] the controller's own limits: the driver's apply after
    limits.voltage_max_v: 150.0  # [V]
    limits.slew_rate_v_per_s: 200000.0   # [V/s]
