"""The last stage before the DAC: NaN guard, voltage clamp and slew-rate limit.

Whatever arrives, the output stays in [voltage_min_v, voltage_max_v] and moves at most
slew_rate_v_per_s * Ts per sample. A non-finite input holds the previous output and is
flagged so the caller can go to its fault path.
"""

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class VoltageLimits:
    voltage_min_v: float = 0.0
    voltage_max_v: float = 150.0
    slew_rate_v_per_s: float = 2.0e5

    def validated(self) -> 'VoltageLimits':
        vals = (self.voltage_min_v, self.voltage_max_v, self.slew_rate_v_per_s)
        if not all(math.isfinite(v) for v in vals):
            raise ValueError('voltage limits must be finite')
        if not self.voltage_min_v < self.voltage_max_v:
            raise ValueError('limits.voltage_min_v must be < limits.voltage_max_v')
        if self.slew_rate_v_per_s <= 0:
            raise ValueError('limits.slew_rate_v_per_s must be > 0')
        return self


class OutputLimiter:
    __slots__ = ('vmin', 'vmax', 'max_step', 'last_v', 'saturated_high', 'saturated_low',
                 'slew_limited')

    def __init__(self, limits: VoltageLimits, ts: float, initial_v: float | None = None) -> None:
        self.set_limits(limits, ts)
        start = limits.voltage_min_v if initial_v is None else initial_v
        self.last_v = min(max(start, limits.voltage_min_v), limits.voltage_max_v)
        self.saturated_high = self.saturated_low = self.slew_limited = False

    def set_limits(self, limits: VoltageLimits, ts: float) -> None:
        limits.validated()
        self.vmin, self.vmax = float(limits.voltage_min_v), float(limits.voltage_max_v)
        self.max_step = float(limits.slew_rate_v_per_s) * ts

    def state(self) -> tuple[float, bool, bool, bool]:
        """(last voltage, saturated high, saturated low, slew limited)."""
        return (self.last_v, self.saturated_high, self.saturated_low, self.slew_limited)

    def restore(self, state: tuple[float, bool, bool, bool]) -> None:
        self.last_v, self.saturated_high, self.saturated_low, self.slew_limited = state

    def step(self, v: float) -> float:
        """Limit one requested voltage; returns the voltage to write."""
        last = self.last_v
        if not math.isfinite(v):          # NaN/inf never reaches the DAC: hold
            v = last
        self.saturated_high = v > self.vmax
        self.saturated_low = v < self.vmin
        if self.saturated_high:
            v = self.vmax
        elif self.saturated_low:
            v = self.vmin
        hi = last + self.max_step
        lo = last - self.max_step
        self.slew_limited = v > hi or v < lo
        if v > hi:
            v = hi
        elif v < lo:
            v = lo
        # A slew step from an old out-of-range value could still overshoot: clamp again.
        if v > self.vmax:
            v = self.vmax
        elif v < self.vmin:
            v = self.vmin
        self.last_v = v
        return v
