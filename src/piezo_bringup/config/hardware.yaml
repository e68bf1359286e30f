# A real stage: a lifecycle driver on a Linux IIO DAC/ADC and the compensation, the fast loop
# (read ADC -> control -> write DAC) in a process of its own. `run_hardware` and
# `hardware.launch.py` read it; docs/guide.md "The fast loop" says how it runs. Rates are
# measured in docs/measurements.md ("make bench"); the hysteresis and PI values are the node
# defaults: identify your stage (`identify_stage --out my_stage --load`) and pass
# my_stage/stage.yaml after this file (docs/guide.md "Identifying your own stage").
/**/driver:
  ros__parameters:
    backend: iio                 # fake | sim | iio | a backend entry point (docs/guide.md)
    iio.device_path: /sys/bus/iio/devices/iio:device0   # the DAC's and ADC's IIO device
    iio.dac_channel: 0           # out_voltage<N>_raw
    iio.adc_channel: 0           # in_voltage<N>_raw
    rate_hz: 10000.0             # [Hz] the highest rate within 2x a bare loop's missed ticks on the 2-core VM (measurements.md "make bench")
    fast_loop.enabled: true      # read -> control -> write in one loop, no middleware inside
    fast_loop.process: true      # ... in a process of its own, its own GIL (a stage: one for every axis)
    dac.bits: 16                 # [bit] DAC resolution
    dac.full_scale_v: 10.0       # [V] DAC output at full code
    amplifier.gain: 15.0         # [V/V] piezo volts per DAC volt
    adc.bits: 16                 # [bit] ADC resolution
    adc.full_scale_v: 10.0       # [V] ADC input at full code
    sensor.gain_m_per_v: 7.5e-06 # [m/V] strain gauge: metres per ADC volt
    safe_voltage_v: 0.0          # [V] piezo voltage at a fault, a stop and exit
    watchdog.timeout_s: 0.5      # [s] no command this long: fault (a VM stalls a busy process ~100 ms)
    limits.voltage_min_v: 0.0    # [V] piezo voltage never below
    limits.voltage_max_v: 150.0  # [V] piezo voltage never above
    limits.slew_rate_v_per_s: 200000.0   # [V/s] piezo voltage never faster
/**/compensation:
  ros__parameters:
    use_sim_time: false          # the wall clock: no /clock on hardware
    rate_hz: 10000.0             # [Hz] must equal the driver's (it refuses to activate otherwise)
    fast_loop.enabled: true      # stepped by the driver's fast loop (run_hardware, launch)
    watchdog.timeout_s: 0.5      # [s] no sample counted this long: fault (checked from the node)
    feedforward.enabled: true    # inverse P-I
    notch.enabled: true          # the 1.88 kHz resonance (needs rate_hz > 4.2 kHz)
    feedback.enabled: true       # PI (+ lead + lag as identified)
    limits.voltage_min_v: 0.0    # [V] as the driver's
    limits.voltage_max_v: 150.0  # [V]
    limits.slew_rate_v_per_s: 200000.0   # [V/s]
