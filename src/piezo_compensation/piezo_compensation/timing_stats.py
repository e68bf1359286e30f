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
