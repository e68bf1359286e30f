"""Fixed-size ring of timing samples: O(1) add in the hot path, percentiles off it."""

import math

import numpy as np


class TimingRing:
    __slots__ = ('_buf', '_i', '_n', 'count')

    def __init__(self, size: int = 4096) -> None:
        self._buf = [0.0] * size      # preallocated: add() never allocates
        self._i = 0
        self._n = size
        self.count = 0

    def add(self, x: float) -> None:
        self._buf[self._i] = x
        self._i = (self._i + 1) % self._n
        self.count += 1

    def percentiles(self, qs: tuple[int, int, int] = (50, 99, 100)) -> list[float]:
        m = min(self.count, self._n)
        if m == 0:
            return [float('nan')] * len(qs)
        return [float(v) for v in np.percentile(np.asarray(self._buf[:m] if
                                                           self.count < self._n else self._buf),
                                                qs)]


class PeriodicSchedule:
    """The ideal tick grid of a fixed-rate loop: lateness, missed ticks, bursts refused.

    With rclpy's EventsExecutor a timer's phase is kept by a timer thread while callbacks
    queue behind a busy executor, so a late callback may be followed at once by the next
    one. ``tick()`` refuses a call that comes less than half a period after the previous
    one (a burst of catch-up steps would write stale commands faster than the slew limit
    assumes, docs/reliability.md D2). Lateness is the delay past the latest grid point; missed
    ticks are grid points that passed without an accepted call.
    """

    __slots__ = ('period_s', 'first_s', 'calls', 'bursts', 'last_s', 'lateness')

    def __init__(self, period_s: float, first_tick_s: float, ring_size: int = 4096) -> None:
        # rclpy keeps timer periods in integer nanoseconds: use the same period, or the
        # grid would drift against the timer by up to 1 ns per tick.
        self.period_s = round(period_s * 1e9) * 1e-9
        self.first_s = first_tick_s
        self.calls = 0
        self.bursts = 0
        self.last_s = -math.inf
        self.lateness = TimingRing(ring_size)

    def tick(self, now_s: float) -> bool:
        """Record a timer call at ``now_s``; False means: a burst, skip this step."""
        if now_s - self.last_s < 0.5 * self.period_s:
            self.bursts += 1
            return False
        self.last_s = now_s
        self.calls += 1
        self.lateness.add((now_s - self.first_s) % self.period_s)
        return True

    def missed(self, now_s: float) -> int:
        """Grid points up to ``now_s`` without an accepted call."""
        expected = int((now_s - self.first_s) / self.period_s) + 1
        return max(0, expected - self.calls)
