"""The fast loop's CPU-share judge (``loop_load``) on hand-driven clocks, in milliseconds."""

import pytest

from piezo_runtime.loop_load import (
    CALIBRATION_S,
    MAX_START_SHARE,
    WINDOW_S,
    LoopLoad,
    highest_rate_that_fits,
)


class Clocks:
    def __init__(self):
        self.wall = self.cpu = 0.0


def _run(load, clocks, seconds, rate_hz, tick_s, spin_s, ticks0=0, cost0=0.0, sleep_cpu_s=0.0):
    """Advance both clocks as a loop with this tick cost would (and ``sleep_cpu_s`` of CPU
    for each sleep: a hypervisor's timer); returns (ticks, cost_sum, windows closed)."""
    period = 1.0 / rate_hz
    ticks, cost, closed = ticks0, cost0, 0
    for _ in range(int(seconds * rate_hz)):
        clocks.wall += period
        clocks.cpu += min(period, tick_s + spin_s + sleep_cpu_s)
        ticks += 1
        cost += tick_s
        if ticks % 32 == 0:
            closed += load.update(clocks.wall, ticks, cost, tick_s)
    return ticks, cost, closed


def _load(rate_hz, spin_s=10e-6):
    c = Clocks()
    return LoopLoad(1.0 / rate_hz, spin_s, clock=lambda: c.wall, cpu_clock=lambda: c.cpu), c


def test_a_tick_that_fits_is_accepted_and_its_share_measured():
    load, c = _load(5000.0)
    _run(load, c, CALIBRATION_S + 0.01, 5000.0, 80e-6, 10e-6)
    assert load.windows == 1 and load.start_refusal() == ''
    assert load.share == pytest.approx(90e-6 * 5000.0, rel=0.02)
    assert load.tick_cost_mean_s == pytest.approx(80e-6)


def test_a_tick_that_does_not_fit_is_refused_with_the_figures_and_a_rate_that_fits():
    load, c = _load(10000.0)
    _run(load, c, CALIBRATION_S + 0.01, 10000.0, 80e-6, 10e-6)
    why = load.start_refusal()
    assert 'rate_hz 10000 does not fit' in why and '90 % of a CPU' in why
    assert 'tick 80.0 us mean' in why and 'about 6250 Hz should fit' in why
    assert (80e-6 * 1.25 + 10e-6) * 6250 <= MAX_START_SHARE < (80e-6 * 1.25 + 10e-6) * 8000


def test_the_rate_hinted_counts_what_a_sleep_costs_and_is_never_the_refused_one():
    # the development VM at 20 kHz: a 24.5 us tick and 10 us spin would fit (69 %), but
    # each sleep costs the thread ~8 us more of CPU, so the loop uses 85 %
    load, c = _load(20000.0)
    _run(load, c, CALIBRATION_S + 0.01, 20000.0, 24.5e-6, 10e-6, sleep_cpu_s=8e-6)
    why = load.start_refusal()
    assert 'rate_hz 20000 does not fit' in why and '85 % of a CPU' in why
    assert 'sleep and the rest 18.0 us' in why
    # the tick counted dearer at a lower rate: 16 kHz was refused in turn there (77 %)
    assert 'about 12500 Hz should fit' in why and '20000 Hz should' not in why


def test_later_windows_report_an_overload():
    load, c = _load(5000.0)
    ticks, cost, _ = _run(load, c, CALIBRATION_S + 0.01, 5000.0, 50e-6, 10e-6)
    assert load.overload() == ''
    _, _, closed = _run(load, c, WINDOW_S + 0.01, 5000.0, 190e-6, 10e-6, ticks, cost)
    assert closed == 1 and 'loop overload' in load.overload()
    assert load.share_max == pytest.approx(1.0, abs=0.05)


def test_the_highest_rate_that_fits():
    assert highest_rate_that_fits(12e-6, 22e-6) == 20000.0     # 37 us a period: 74 %
    assert highest_rate_that_fits(23e-6, 21e-6) == 12500.0     # the VM with the plant
    assert highest_rate_that_fits(80e-6, 10e-6) == 6250.0
    assert highest_rate_that_fits(5e-3, 10e-6) == 0.0
