"""Notch filter of eq. 7, its design from an identified model, and a stateful biquad.

Design: centre f0 at the lightly damped resonance, zeta1 = that resonance's damping,
zeta2 = 1 (§4.1); for the paper's eq. 8 that gives eq. 9's numerator 1005 s exactly and a
denominator 2*zeta2*w0 = 23 599 s (the paper prints 23 115, i.e. zeta2 = 0.9795 at 1878 Hz,
or zeta2 = 1 at 1839.5 Hz: a rounding or typo in the paper, we keep zeta2 = 1).

Discretisation: Tustin pre-warped at f0 (python-control's ``sample_system``) so the notch
centre lands exactly on f0 at any rate. The per-sample filter is a hand-written transposed
direct-form II biquad on Python floats: ``scipy.signal.lfilter`` per sample costs ~13 us
(measured on these 2-core machines), the biquad ~1 us. Its state is explicit (zi in, zf
out), like lfilter's.
"""

import math
from dataclasses import dataclass

import control
import numpy as np
from control.xferfcn import TransferFunction
from numpy import ndarray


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


def notch_tf(params: NotchParams) -> TransferFunction:
    """Continuous-time eq. 7 as a python-control transfer function."""
    w0 = 2 * math.pi * params.f0_hz
    return control.tf([1, 2 * params.zeta1 * w0, w0 ** 2], [1, 2 * params.zeta2 * w0, w0 ** 2])


def notch_from_model(sys_ct: TransferFunction) -> NotchParams:
    """§4.1 design: centre on the least damped complex pole pair of ``sys_ct``, zeta2 = 1."""
    poles = np.asarray(control.poles(sys_ct))
    cplx = poles[np.abs(poles.imag) > 1e-9]
    if len(cplx) == 0:
        raise ValueError('the model has no resonance (no complex poles) to notch')
    wn = np.abs(cplx)
    zeta = -cplx.real / wn
    i = int(np.argmin(zeta))
    return NotchParams(f0_hz=float(wn[i] / (2 * math.pi)), zeta1=float(zeta[i]), zeta2=1.0)


def notch_discrete(params: NotchParams, rate_hz: float) -> TransferFunction:
    """Tustin, pre-warped at f0, with the sample time carried by the system."""
    params.validated(rate_hz)
    return control.sample_system(notch_tf(params), 1.0 / rate_hz, method='tustin',
                                 prewarp_frequency=2 * math.pi * params.f0_hz)


def biquad_coefficients(params: NotchParams, rate_hz: float) -> tuple[float, ...]:
    """(b0, b1, b2, a1, a2) of the discrete notch, a0 normalised to 1."""
    return section_coefficients(notch_discrete(params, rate_hz))


def section_coefficients(sysd: TransferFunction) -> tuple[float, ...]:
    """(b0, b1, b2, a1, a2), a0 normalised to 1, of a discrete section of order <= 2
    (a first-order one gets b2 = a2 = 0), for ``Biquad``."""
    num = np.asarray(sysd.num[0][0], float)
    den = np.asarray(sysd.den[0][0], float)
    if len(num) > len(den) or len(den) > 3:
        raise ValueError('not a proper section of order <= 2')
    num = np.concatenate([np.zeros(len(den) - len(num)), num]) / den[0]
    den = den / den[0]
    num, den = np.pad(num, (0, 3 - len(num))), np.pad(den, (0, 3 - len(den)))
    return tuple(float(c) for c in (num[0], num[1], num[2], den[1], den[2]))


class Biquad:
    """Transposed direct-form II second-order section with explicit state [s1, s2]."""

    __slots__ = ('b0', 'b1', 'b2', 'a1', 'a2', 's1', 's2')

    def __init__(self, coefficients: tuple[float, ...], state: tuple[float, float] = (0.0, 0.0)
                 ) -> None:
        self.b0, self.b1, self.b2, self.a1, self.a2 = coefficients
        self.s1, self.s2 = float(state[0]), float(state[1])

    def set_coefficients(self, coefficients: tuple[float, ...]) -> None:
        """Swap coefficients at a sample boundary; the state is kept."""
        self.b0, self.b1, self.b2, self.a1, self.a2 = coefficients

    def reset_to(self, x: float) -> None:
        """State of a filter that has seen a constant input x forever (DC gain 1 notch)."""
        y = x * (self.b0 + self.b1 + self.b2) / (1.0 + self.a1 + self.a2)
        self.s2 = self.b2 * x - self.a2 * y
        self.s1 = self.b1 * x - self.a1 * y + self.s2

    def step(self, x: float) -> float:
        y = self.b0 * x + self.s1
        self.s1 = self.b1 * x - self.a1 * y + self.s2
        self.s2 = self.b2 * x - self.a2 * y
        return y

    @property
    def state(self) -> tuple[float, float]:
        return (self.s1, self.s2)

    def filter(self, x: ndarray, state: tuple[float, float] | None = None
               ) -> tuple[ndarray, tuple[float, float]]:
        """Whole array with zi in, zf out (does not touch self's state)."""
        f = Biquad((self.b0, self.b1, self.b2, self.a1, self.a2), state or self.state)
        y = np.array([f.step(float(xi)) for xi in np.asarray(x, float)])
        return y, f.state
