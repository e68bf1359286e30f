"""Highest wall-clock rate the driver + compensation loop sustains (docs/design.md §4).

Runs the hardware graph in one process (driver on the fake backend, compensation stepping once
per displacement sample) for a few seconds at each candidate rate and prints achieved rate,
missed ticks, lateness and the share of samples that got their command back in time. The
hardware launch file's default rate is the highest one here with < 1 % missed samples.

    .venv/bin/python benchmarks/bench_hardware_rate.py [--seconds 5] [--rates 1000 2000 ...]
"""

import argparse
import time

import rclpy
from rclpy.experimental import EventsExecutor

from piezo_bringup.run_graph import default_discovery, ros_args
from piezo_bringup.run_hardware import activate, make_hardware_nodes
from piezo_compensation.ros.runner import spin_for
from piezo_stage_driver.backends.fake import FakeBackend


def run_at(rate_hz, seconds):
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    params = ['-p', f'rate_hz:={float(rate_hz)!r}', '-p', 'backend:=fake',
              '-p', 'notch.enabled:=false', '-p', f'notch.f0_hz:={0.4 * rate_hz!r}',
              '-p', 'watchdog.timeout_s:=0.5']
    fake = FakeBackend(log_limit=10000)
    driver, comp = make_hardware_nodes(ros_args(use_sim_time=False, extra=params),
                                       backend_factory=lambda v: fake, context=ctx)
    ex = EventsExecutor(context=ctx)
    ex.add_node(driver)
    ex.add_node(comp)
    activate(driver)
    spin_for(ex, 1.0, 0.01)
    n0, c0 = driver.core.n.samples, comp.loop.counters.samples
    m0 = driver.missed_ticks(time.monotonic())
    t0 = time.monotonic()
    spin_for(ex, seconds, 0.01)
    dt = time.monotonic() - t0
    n = driver.core.n.samples - n0
    missed = driver.missed_ticks(time.monotonic()) - m0
    bursts = driver._schedule.bursts
    l50, l99, lmax = driver._schedule.lateness.percentiles()
    stepped = comp.loop.counters.samples - c0
    faults = driver.core.n.faults + comp.loop.counters.faults
    driver.core.safe_exit()
    for node in (driver, comp):
        ex.remove_node(node)
        node.destroy_node()
    ex.shutdown()
    rclpy.shutdown(context=ctx)
    expected = rate_hz * dt
    return dict(rate_hz=rate_hz, achieved_hz=n / dt, missed_pct=100 * missed / expected,
                lateness_p50_us=l50 * 1e6,
                lateness_p99_us=l99 * 1e6, lateness_max_us=lmax * 1e6,
                commands_per_sample=stepped / max(n, 1), faults=faults, bursts=bursts)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seconds', type=float, default=5.0)
    parser.add_argument('--rates', type=float, nargs='+',
                        default=[1000, 2000, 3000, 4000, 5000, 6000])
    a = parser.parse_args()
    default_discovery()
    print(f'{"rate Hz":>8} {"achieved":>9} {"missed %":>9} {"late p50 us":>12} '
          f'{"p99 us":>9} {"max us":>9} {"cmd/sample":>10} {"faults":>6} {"bursts":>6}')
    best = None
    for r in a.rates:
        x = run_at(r, a.seconds)
        print(f'{r:8.0f} {x["achieved_hz"]:9.1f} {x["missed_pct"]:9.2f} '
              f'{x["lateness_p50_us"]:12.1f} {x["lateness_p99_us"]:9.1f} '
              f'{x["lateness_max_us"]:9.1f} {x["commands_per_sample"]:10.3f} {x["faults"]:6d} '
              f'{x["bursts"]:6d}')
        if x['missed_pct'] < 1.0 and x['faults'] == 0 and x['commands_per_sample'] > 0.99:
            best = r
    print(f'highest rate with < 1 % missed samples, no fault, every sample commanded: {best} Hz')


if __name__ == '__main__':
    main()
