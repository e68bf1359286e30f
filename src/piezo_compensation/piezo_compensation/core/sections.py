"""Second-order sections of the control path: Tustin discretisation and a stateful biquad.

Why by hand: python-control's ``sample_system`` is what the design and the analysis use
(``design.notch_sys``, ``design.lead_sys``), and the tests hold these coefficients to it to
1e-12. The real-time loop process, though, rebuilds its sections whenever a parameter set
arrives, between two ticks, and must not load python-control (nor scipy) to do it: their
import costs seconds and ~100 MB in a process that should hold only the loop. The bilinear
substitution of a section of order <= 2 is a few lines of arithmetic.

:class:`Biquad` is a transposed direct-form II section on Python floats:
``scipy.signal.lfilter`` per sample costs ~13 us (measured on these 2-core machines), the
biquad ~1 us. Its state is explicit (zi in, zf out), like lfilter's.
"""

import math
from collections.abc import Sequence

import numpy as np
from numpy import ndarray


def tustin_coefficients(num: Sequence[float], den: Sequence[float], rate_hz: float,
                        prewarp_hz: float = 0.0) -> tuple[float, ...]:
    """(b0, b1, b2, a1, a2), a0 normalised to 1, of the continuous section num(s)/den(s)
    (coefficients highest power first, order <= 2) under s = K (z - 1) / (z + 1), with
    K = 2 rate_hz, or pre-warped so that ``prewarp_hz`` maps exactly. A first-order section
    stays first order (b2 = a2 = 0): no pole at z = -1 to cancel."""
    order = len(den) - 1
    if not 1 <= order <= 2 or len(num) > len(den):
        raise ValueError('not a proper section of order 1 or 2')
    if prewarp_hz > 0.0:
        w = 2.0 * math.pi * prewarp_hz
        k = w / math.tan(w / (2.0 * rate_hz))
    else:
        k = 2.0 * rate_hz
    n = [0.0] * (len(den) - len(num)) + [float(c) for c in num]
    d = [float(c) for c in den]
    if order == 1:        # (c1 s + c0) (z + 1) -> z: c1 K + c0, 1: c0 - c1 K
        bz = (n[0] * k + n[1], n[1] - n[0] * k, 0.0)
        az = (d[0] * k + d[1], d[1] - d[0] * k, 0.0)
    else:                 # (c2 s^2 + c1 s + c0) (z + 1)^2
        kk = k * k
        bz = (n[0] * kk + n[1] * k + n[2], 2.0 * (n[2] - n[0] * kk), n[0] * kk - n[1] * k + n[2])
        az = (d[0] * kk + d[1] * k + d[2], 2.0 * (d[2] - d[0] * kk), d[0] * kk - d[1] * k + d[2])
    a0 = az[0]
    return (bz[0] / a0, bz[1] / a0, bz[2] / a0, az[1] / a0, az[2] / a0)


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
