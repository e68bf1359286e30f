"""A phase-lead with a low-pass after the PI: the feedback's second-order section.

    C_lead(s) = (1 + s / w_z) / ((1 + s / w_p) (1 + s / w_l)),   w = 2 pi f,  C_lead(0) = 1

What limits this stage's feedback is phase lag (the sample of computation, the zero-order
hold and the plant's own lag; ``design.delay_sweep``), not the resonance: a lead between
``zero_hz`` and ``pole_hz`` gives back phase where the loop crosses over, the low-pass at
``lowpass_hz`` takes the lead's extra gain back down before the resonance and Nyquist, so the
gain margin is kept. ``lowpass_hz`` 0 leaves the low-pass out (first order). DC gain 1: the
PI's integral, the 2-DOF hand-over and the anti-windup see the same signal level as without.

Discretised with Tustin (``sections.tustin_coefficients``, equal to python-control's
``sample_system``: ``design.lead_discrete``), run by ``sections.Biquad`` (explicit state,
~1 us a sample). No python-control here: the loop process builds its lead from this module.
"""

import math
from dataclasses import dataclass

import numpy as np

from .sections import tustin_coefficients


@dataclass(frozen=True)
class LeadParams:
    zero_hz: float = 1500.0
    pole_hz: float = 6000.0
    lowpass_hz: float = 0.0          # 0: no low-pass

    def validated(self, rate_hz: float) -> 'LeadParams':
        top = 0.45 * rate_hz
        for name in ('zero_hz', 'pole_hz', 'lowpass_hz'):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f'lead.{name} must be finite')
        if not 1.0 <= self.zero_hz < self.pole_hz < top:
            raise ValueError(f'lead: need 1 Hz <= zero_hz ({self.zero_hz:g}) < pole_hz '
                             f'({self.pole_hz:g}) < 0.45*rate_hz = {top:g} Hz')
        if self.lowpass_hz != 0.0 and not 1.0 <= self.lowpass_hz < top:
            raise ValueError(f'lead.lowpass_hz = {self.lowpass_hz:g} Hz must be 0 (off) or '
                             f'in [1, 0.45*rate_hz = {top:g} Hz)')
        return self


def lead_polynomials(params: LeadParams) -> tuple[list[float], list[float]]:
    """Numerator and denominator in s, highest power first (DC gain 1)."""
    wz, wp = 2 * math.pi * params.zero_hz, 2 * math.pi * params.pole_hz
    num = np.array([1.0 / wz, 1.0])
    den = np.array([1.0 / wp, 1.0])
    if params.lowpass_hz:
        den = np.polymul(den, [1.0 / (2 * math.pi * params.lowpass_hz), 1.0])
    return [float(c) for c in num], [float(c) for c in den]


def lead_biquad_coefficients(params: LeadParams, rate_hz: float) -> tuple[float, ...]:
    """(b0, b1, b2, a1, a2) of the discrete section (Tustin, no pre-warping: the section
    has no centre frequency), a0 normalised to 1 (first order: b2 = a2 = 0)."""
    params.validated(rate_hz)
    return tustin_coefficients(*lead_polynomials(params), rate_hz)
