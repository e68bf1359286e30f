"""Fixed-size ring of timing samples: O(1) add in the hot path, percentiles off it."""

import numpy as np


class TimingRing:
    __slots__ = ('_buf', '_i', '_n', 'count')

    def __init__(self, size=4096):
        self._buf = [0.0] * size      # preallocated: add() never allocates
        self._i = 0
        self._n = size
        self.count = 0

    def add(self, x):
        self._buf[self._i] = x
        self._i = (self._i + 1) % self._n
        self.count += 1

    def percentiles(self, qs=(50, 99, 100)):
        m = min(self.count, self._n)
        if m == 0:
            return [float('nan')] * len(qs)
        return [float(v) for v in np.percentile(np.asarray(self._buf[:m] if
                                                           self.count < self._n else self._buf),
                                                qs)]


class PeriodicSchedule:
    """Ideal tick times of a fixed-rate loop: lateness of each tick, overruns skipped.

    After an overrun of more than one period the schedule jumps forward and counts the
    skipped ticks instead of running them back to back: a burst of catch-up steps would
    apply stale commands (RELIABILITY D2).
    """

    __slots__ = ('period_s', 'next_s', 'missed', 'lateness')

    def __init__(self, period_s, start_s, ring_size=4096):
        self.period_s = period_s
        self.next_s = start_s
        self.missed = 0
        self.lateness = TimingRing(ring_size)

    def tick(self, now_s):
        """Record a tick at ``now_s``; returns the number of ticks skipped before it."""
        self.lateness.add(now_s - self.next_s)
        self.next_s += self.period_s
        behind = now_s - self.next_s
        if behind > self.period_s:
            skipped = int(behind / self.period_s)
            self.missed += skipped
            self.next_s += skipped * self.period_s
            return skipped
        return 0
