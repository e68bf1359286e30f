"""Notch filter of eq. 7 and its discrete coefficients (the analysis with python-control:
``design.notch_tf``, ``design.notch_discrete``, ``design.notch_from_model``).

Design: centre f0 at the lightly damped resonance, zeta1 = that resonance's damping,
zeta2 = 1 (§4.1); for the paper's eq. 8 that gives eq. 9's numerator 1005 s exactly and a
denominator 2*zeta2*w0 = 23 599 s (the paper prints 23 115, i.e. zeta2 = 0.9795 at 1878 Hz,
or zeta2 = 1 at 1839.5 Hz: a rounding or typo in the paper, we keep zeta2 = 1).

Discretisation: Tustin pre-warped at f0 so the notch centre lands exactly on f0 at any rate
(``sections.tustin_coefficients``, equal to python-control's ``sample_system``); the
per-sample filter is ``sections.Biquad``. No python-control here: the loop process builds
its notch from this module.
"""

import math
from dataclasses import dataclass

from .sections import tustin_coefficients


@dataclass(frozen=True)
class NotchParams:
    f0_hz: float = 1878.0
    zeta1: float = 0.0426
    zeta2: float = 1.0

    def validated(self, rate_hz: float) -> 'NotchParams':
        for name in ('f0_hz', 'zeta1', 'zeta2'):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f'notch.{name} must be finite')
        if not (0 < self.zeta1 <= 10 and 0 < self.zeta2 <= 10):
            raise ValueError('notch damping zeta1 and zeta2 must be in (0, 10]')
        # Below 1 Hz a notch is meaningless and its discretisation ill-conditioned.
        if not 1.0 <= self.f0_hz < 0.45 * rate_hz:
            raise ValueError(
                f'notch.f0_hz = {self.f0_hz:g} Hz must be in [1, 0.45*rate_hz = '
                f'{0.45 * rate_hz:g} Hz)')
        return self


def notch_polynomials(params: NotchParams) -> tuple[list[float], list[float]]:
    """Eq. 7's numerator and denominator in s, highest power first."""
    w0 = 2 * math.pi * params.f0_hz
    return [1.0, 2 * params.zeta1 * w0, w0 ** 2], [1.0, 2 * params.zeta2 * w0, w0 ** 2]


def biquad_coefficients(params: NotchParams, rate_hz: float) -> tuple[float, ...]:
    """(b0, b1, b2, a1, a2) of the discrete notch (Tustin pre-warped at f0), a0 = 1."""
    params.validated(rate_hz)
    return tustin_coefficients(*notch_polynomials(params), rate_hz, prewarp_hz=params.f0_hz)
