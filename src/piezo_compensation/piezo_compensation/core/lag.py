"""A phase-lag on the error before the PI: loop gain where the feedforward's residual lives.

    C_lag(s) = (s + w_z) / (s + w_p),   w = 2 pi f,  w_p < w_z,  C_lag(inf) = 1,
    C_lag(0) = zero_hz / pole_hz

With the 2-DOF feedforward, what is left for the feedback at first sight is the inverse
model's residual: the hysteresis the P-I fit missed, at the harmonics of the scan, and the
creep, below a few tens of hertz. There |S| = 1 / |1 + L| sets the error, and a PI's
integral alone gives |L| ~ f_c / f. The lag multiplies |L| by up to zero_hz / pole_hz below
its zero, for a phase cost at the crossover of about atan(zero_hz / f_c): placed a decade
below it (``design.lag_for``, the classical rule), ~6 degrees, which the PI tuned with it in
the loop gives back against the same margins. It is not in the paper (its feedback is PI +
notch); ``lag.enabled`` off leaves the chain as the paper's.

Why on the error, before the PI, and not after it like the lead: the PI's output keeps its
meaning (metres of command, what the 2-DOF hand-over shifts, what the integral bounds and
the anti-windup act on); a DC gain of 30 after the PI would scale all of that. The pole at
``pole_hz`` > 0 keeps the section stable on its own (a second integrator would wind up
whenever the actuator saturates). Discretised with Tustin (``sections.tustin_coefficients``,
equal to python-control's ``sample_system``: ``design.lag_discrete``), a first-order
``sections.Biquad``: ~0.5 us a sample. No python-control here (the loop process builds it).
"""

import math
from dataclasses import dataclass

from .sections import tustin_coefficients


@dataclass(frozen=True)
class LagParams:
    zero_hz: float = 30.0
    pole_hz: float = 1.0

    @property
    def dc_gain(self) -> float:
        """|C_lag(0)|: how much more loop gain the section gives far below its zero."""
        return self.zero_hz / self.pole_hz

    def validated(self, rate_hz: float) -> 'LagParams':
        top = 0.45 * rate_hz
        for name in ('zero_hz', 'pole_hz'):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f'lag.{name} must be finite')
        if not 0.0 < self.pole_hz < self.zero_hz < top:
            raise ValueError(f'lag: need 0 < pole_hz ({self.pole_hz:g}) < zero_hz '
                             f'({self.zero_hz:g}) < 0.45*rate_hz = {top:g} Hz')
        return self


def lag_polynomials(params: LagParams) -> tuple[list[float], list[float]]:
    """Numerator and denominator in s, highest power first (high-frequency gain 1)."""
    return [1.0, 2 * math.pi * params.zero_hz], [1.0, 2 * math.pi * params.pole_hz]


def lag_biquad_coefficients(params: LagParams, rate_hz: float) -> tuple[float, ...]:
    """(b0, b1, b2, a1, a2) of the discrete first-order section (Tustin, b2 = a2 = 0)."""
    params.validated(rate_hz)
    return tustin_coefficients(*lag_polynomials(params), rate_hz)
