"""How much of a CPU the fast loop uses, and whether its rate fits: measured, never assumed.

Why: a SCHED_FIFO thread that keeps a CPU busy for more than the kernel's real-time budget
(``/proc/sys/kernel/sched_rt_runtime_us`` of every ``sched_rt_period_us``: 95 % by default)
is stopped for the rest of that period, about 50 ms: as long as a stage's watchdogs. The
loop sleeps part of every period, so its share of the CPU is its tick cost plus its spin
over the period; a rate whose tick does not fit must be refused when the loop starts, with
the figures, not discovered as a fault during an identification.

:class:`LoopLoad` turns the loop's own counts (ticks, the summed and largest tick cost) and
its thread's CPU time into the CPU share over windows of ``window_s``. The loop calls
``update`` every few ticks (O(1), no allocation); the first window after start decides
whether the rate is accepted (``MAX_START_SHARE``), every later one whether the loop is
overloaded (``MAX_RUNNING_SHARE``: reported; the loop sleeps a share of every period
whatever its tick cost, ``fast_loop.MIN_IDLE_SHARE``, so the kernel never stops it).
"""

import math
import time
from collections.abc import Callable

MAX_START_SHARE = 0.75        # the first window: refuse the rate above this CPU share
MAX_RUNNING_SHARE = 0.85      # later windows: reported as an overload above this
CALIBRATION_S = 0.3           # the first window
WINDOW_S = 0.25               # later windows
TICK_GROWTH = 1.25            # a tick at a lower rate, against the one measured (above)
NICE_RATES_HZ = (20000, 16000, 12500, 10000, 8000, 6250, 5000, 4000, 2500, 2000, 1000, 500)


def rt_budget_share() -> float:
    """The kernel's real-time budget as a share of a CPU (1.0 when unlimited or unknown)."""
    try:
        with open('/proc/sys/kernel/sched_rt_runtime_us') as f:
            runtime = int(f.read())
        with open('/proc/sys/kernel/sched_rt_period_us') as f:
            period = int(f.read())
    except (OSError, ValueError):
        return 1.0
    return 1.0 if runtime < 0 or period <= 0 else runtime / period


def highest_rate_that_fits(tick_s: float, rest_s: float,
                           share: float = MAX_START_SHARE) -> float:
    """The highest of ``NICE_RATES_HZ`` at which a period's CPU stays within ``share`` of a
    CPU (0 if none), from what the loop measured at its own rate: ``tick_s`` for a tick and
    ``rest_s`` for the rest of a period (the spin, and what one sleep costs the thread).

    Why both, and why the tick counted ``TICK_GROWTH`` dearer: on the development VM a timer
    sleep costs about 21 us of CPU (the hypervisor's timer), more than the tick itself, and
    about the same at every rate, while the tick costs more at a lower rate (the caches go
    colder in a longer sleep: 23 us at 20 kHz, 26 at 16 kHz, 39 at 10 kHz with the simulated
    plant). A hint from tick + spin alone named the very rate it refused ("20000 Hz does not
    fit ... at most 20000 Hz fits"); one scaled from the period's CPU alone named 16 kHz,
    which was refused in turn (77 %); this one names 12.5 kHz, which ran (59 %)."""
    for rate in NICE_RATES_HZ:
        if (tick_s * TICK_GROWTH + rest_s) * rate <= share:
            return float(rate)
    return 0.0


def load_figures(share: float, share_max: float, cost_mean_s: float,
                 cost_max_s: float) -> dict[str, float]:
    """The figures ``/diagnostics`` carries, in percent and microseconds."""
    return {'loop_cpu_pct': share * 100.0, 'loop_cpu_max_pct': share_max * 100.0,
            'tick_cost_mean_us': cost_mean_s * 1e6, 'tick_cost_max_us': cost_max_s * 1e6}


class LoopLoad:
    __slots__ = ('period_s', 'spin_s', 'cpu_clock', 'share', 'share_max', 'tick_cost_mean_s',
                 'tick_cost_max_s', 'windows', '_t0', '_cpu0', '_ticks0', '_cost0', '_window_s',
                 'clock', 'calibration_s')

    def __init__(self, period_s: float, spin_s: float,
                 clock: Callable[[], float] = time.monotonic,
                 cpu_clock: Callable[[], float] = time.thread_time,
                 calibration_s: float = CALIBRATION_S) -> None:
        self.period_s, self.spin_s = period_s, spin_s
        self.calibration_s = calibration_s           # the first window's length
        self.clock, self.cpu_clock = clock, cpu_clock
        self.share = self.share_max = math.nan       # CPU share of the last window
        self.tick_cost_mean_s = self.tick_cost_max_s = math.nan
        self.windows = 0
        self.start(clock(), 0, 0.0)

    def start(self, now_s: float, ticks: int, cost_sum_s: float) -> None:
        self._t0, self._cpu0 = now_s, self.cpu_clock()
        self._ticks0, self._cost0 = ticks, cost_sum_s
        self._window_s = self.calibration_s if self.windows == 0 else WINDOW_S

    def update(self, now_s: float, ticks: int, cost_sum_s: float, cost_max_s: float) -> bool:
        """The loop's totals so far (ticks, summed tick cost) and the largest tick cost of
        this window; True when a window just closed (``share`` and the costs are new)."""
        wall = now_s - self._t0
        if wall < self._window_s:
            return False
        cpu = self.cpu_clock() - self._cpu0
        n = ticks - self._ticks0
        self.share = cpu / wall
        self.share_max = self.share if self.windows == 0 else max(self.share_max, self.share)
        self.tick_cost_mean_s = (cost_sum_s - self._cost0) / n if n > 0 else math.nan
        self.tick_cost_max_s = cost_max_s
        self.windows += 1
        self.start(now_s, ticks, cost_sum_s)
        return True

    @property
    def cpu_per_tick_s(self) -> float:
        """CPU per tick over the last window: tick, spin, sleep and what runs between."""
        return self.share * self.period_s

    @property
    def rest_per_tick_s(self) -> float:
        """CPU per period outside the tick: spin, sleep (the timer's own cost) and the rest."""
        return self.cpu_per_tick_s - self.tick_cost_mean_s

    def describe(self) -> str:
        return (f'the loop used {self.share * 100:.0f} % of a CPU at '
                f'{1.0 / self.period_s:g} Hz ({self.cpu_per_tick_s * 1e6:.1f} us a period: '
                f'tick {self.tick_cost_mean_s * 1e6:.1f} us mean, '
                f'{self.tick_cost_max_s * 1e6:.1f} us max; spin (up to {self.spin_s * 1e6:g} us), '
                f'sleep and the rest {self.rest_per_tick_s * 1e6:.1f} us; '
                f'period {self.period_s * 1e6:.1f} us)')

    def start_refusal(self) -> str:
        """After the first window: why the rate does not fit, or ''."""
        if not self.share > MAX_START_SHARE:
            return ''
        fits = highest_rate_that_fits(self.tick_cost_mean_s, self.rest_per_tick_s)
        hint = (f'; about {fits:g} Hz should fit (pick it with rate_hz; `make bench` measures '
                'your machine)') if fits else ''
        return (f'rate_hz {1.0 / self.period_s:g} does not fit: {self.describe()}, more than '
                f'{MAX_START_SHARE * 100:.0f} % (a real-time loop above '
                f'{rt_budget_share() * 100:.0f} % is stopped by the kernel){hint}')

    def overload(self) -> str:
        """After a later window: why the loop is overloaded, or ''."""
        if not self.share > MAX_RUNNING_SHARE:
            return ''
        return (f'loop overload: {self.describe()}, more than {MAX_RUNNING_SHARE * 100:.0f} %'
                ': ticks are skipped (missed) to keep the kernel from stopping the loop')
