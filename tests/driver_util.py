"""Helpers for driver tests: a fake IIO sysfs tree and the invariants (docs/reliability.md)."""

import math
import os
import time


def wait_for(predicate, timeout_s=30.0, every_s=0.01):
    """Poll ``predicate`` until it holds or ``timeout_s`` passes; whether it held (tests
    wait for a condition with a deadline, never a fixed sleep)."""
    t_end = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > t_end:
            return False
        time.sleep(every_s)
    return True


def make_iio_tree(root, dac_code=0, adc_code=0, scale=True):
    """A folder that looks like /sys/bus/iio/devices/iio:deviceN for a 0-10 V 16-bit pair."""
    os.makedirs(root, exist_ok=True)
    files = {'out_voltage0_raw': f'{dac_code}\n', 'in_voltage0_raw': f'{adc_code}\n'}
    if scale:
        files['out_voltage0_scale'] = f'{10000 / 65536!r}\n'     # mV per LSB
        files['in_voltage_scale'] = f'{10000 / 65536!r}\n'       # shared form
    for name, text in files.items():
        with open(os.path.join(root, name), 'w') as f:
            f.write(text)
    return root


def active_hardware_nodes(ctx, config_path, *params):
    """run_hardware's driver + compensation on ``config_path`` (``-p`` overrides in
    ``params``), activated, on an executor of their own: (ex, driver, comp)."""
    from rclpy.experimental import EventsExecutor

    from piezo_bringup.run_graph import ros_args
    from piezo_bringup.run_hardware import activate, make_hardware_nodes
    extra = [a for p in params for a in ('-p', p)]
    driver, comp = make_hardware_nodes(ros_args([config_path], use_sim_time=False,
                                                extra=extra), context=ctx)
    activate(driver, comp)
    ex = EventsExecutor(context=ctx)
    for n in (driver, comp):
        ex.add_node(n)
    return ex, driver, comp


def close_hardware_nodes(ex, driver, comp):
    """Stop a driver's fast loop (a failed assertion must leave no loop process behind),
    ramp its backend to the safe voltage, and destroy both nodes and the executor."""
    driver.stop_fast_loop()
    if driver.core is not None:
        driver.core.safe_exit()
    for n in (driver, comp):
        ex.remove_node(n)
        n.destroy_node()
    ex.shutdown()


def read_code(root, name='out_voltage0_raw'):
    """The code in a fake sysfs attribute, read as the backend reads: one pread at offset 0.

    A regular file is not sysfs: a loop process rewriting it (pwrite, then truncate) while
    ``open().read()`` read it in two calls once gave '0\n81\n' (the old '0\n', then the
    rest of a new '1081\n'). One pread sees the new value first, perhaps with the stale
    tail of a longer old one before the truncate: the first line is the value."""
    fd = os.open(os.path.join(root, name), os.O_RDONLY)
    try:
        return int(os.pread(fd, 64, 0).split(b'\n', 1)[0])
    finally:
        os.close(fd)


def check_invariants(log, gain=15.0, vmin=0.0, vmax=150.0, slew_v_per_s=2e5, rate_hz=2000.0,
                     bits=16, lsb_v=10.0 / 65536):
    """The invariants (docs/reliability.md) on a write log of (t, dac_v, code); returns the
    count checked.

    The slew bound is per write (the driver's limiter steps once per write), with one LSB of
    quantisation allowed on top.
    """
    step = slew_v_per_s / rate_hz + gain * lsb_v
    prev = None
    for _, dac_v, code in log:
        assert isinstance(code, int) and 0 <= code <= 2 ** bits - 1, code
        v = dac_v * gain
        assert math.isfinite(v)
        assert vmin - gain * lsb_v <= v <= vmax + gain * lsb_v, v
        if prev is not None:
            assert abs(v - prev) <= step + 1e-9, (prev, v, step)
        prev = v
    return len(log)
