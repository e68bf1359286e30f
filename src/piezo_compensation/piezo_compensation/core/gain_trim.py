"""An online estimate of the stage's gain against its identified model, to trim the command.

Why: the feedforward (the inverse P-I, the 2-DOF inverse) is exactly as good as the model's
gain. A stage whose gain is 10 % above what was identified (warmer, another load, another
amplifier) leaves 10 % of every motion to the feedback, and at 50-100 Hz the feedback keeps
a quarter to a half of it (|S| there): first-sight error x3.5-x4 of nominal on the
simulated stage (``benchmarks/bench_robustness.py``). No feedback tuned within the
resonance's gain margin can win that back; knowing the gain can.

What it estimates: the ratio g of the measured displacement y to the command u the inverse
P-I was given (after the trim: what the stage was asked to do, in metres), as a least-squares
fit y ~ g u with exponential forgetting (time constant ``time_constant_s``). Both signals go
through the same band-pass first (a first-order high-pass at BAND_LOW_HZ times a first-order
low-pass at BAND_HIGH_HZ, one Tustin ``sections.Biquad`` per signal): below it live
creep, drift and the integrator's static share, which are not gain; above it the resonance,
the delay's phase and the sensor noise. The chain then divides its command by g, so the
loop, the feedforward and the learning filter see the plant they were designed on.

When it learns: only while the band-passed command is at least MIN_EXCITATION_M rms (a
hold says nothing about gain), never from samples where the voltage or the inverse's input
was clamped or slew-limited (the stage then did not get what the model says; the band-pass
remembers such a sample: HOLD_S after it), and not while ``frozen`` (the chain freezes it during
learning runs, which cancel the periodic error themselves against a fixed plant). The
estimate stays within GAIN_MIN..GAIN_MAX: beyond that the model is wrong, not drifted, and
the stage needs identifying again.

What it costs and cannot do: 0.24-0.47 us a sample (bench_core). A P-I model whose error depends
on the amplitude gives an estimate that does too: on the simulated stage a nominal plant
reads 1.005-1.03 after other motion, so a trim is a trade for a stage whose gain moves, off
by default (``gain_trim.enabled``). It corrects a gain, not a shape: a shifted resonance or a
wrong hysteresis loop stay what they were.
"""

import math
from dataclasses import dataclass
from typing import Any

from .sections import Biquad, tustin_coefficients

BAND_LOW_HZ = 2.0           # high-pass on command and measurement [Hz]
BAND_HIGH_HZ = 100.0        # low-pass on both [Hz]
MIN_EXCITATION_M = 1e-6     # band-passed command rms needed to update the gain [m]
HOLD_S = 3.0 / (2.0 * math.pi * BAND_LOW_HZ)  # after a clamped sample, not learned [s]:
#                                              3 time constants of the high-pass
GAIN_MIN, GAIN_MAX = 0.75, 1.33


@dataclass(frozen=True)
class GainTrimParams:
    enabled: bool = False
    time_constant_s: float = 0.5

    def validated(self) -> 'GainTrimParams':
        t = self.time_constant_s
        if not (math.isfinite(t) and 0.01 <= t <= 3600.0):
            raise ValueError(f'gain_trim.time_constant_s = {t!r} must lie in [0.01, 3600] s')
        return self


class GainTrim:
    """The estimator's state; ``update`` once a sample, ``inverse_gain`` to scale by."""

    # inverse_gain is 1 / gain, kept so that the per-sample path multiplies, not divides
    __slots__ = ('rate_hz', 'gain', 'inverse_gain', 'frozen', '_band_u', '_band_y', '_a_mean',
                 '_hold_samples', '_hold', '_fresh', '_uu', '_uy', '_min_uu')

    def __init__(self, params: GainTrimParams, rate_hz: float) -> None:
        self.rate_hz = rate_hz
        wl, wh = 2.0 * math.pi * BAND_LOW_HZ, 2.0 * math.pi * BAND_HIGH_HZ
        # s / (s + wl) * wh / (s + wh): the same section on command and measurement
        band = tustin_coefficients([wh, 0.0], [1.0, wl + wh, wl * wh], rate_hz)
        self._band_u, self._band_y = Biquad(band), Biquad(band)
        self._hold_samples = int(round(HOLD_S * rate_hz))
        self._min_uu = MIN_EXCITATION_M * MIN_EXCITATION_M
        self.frozen = False
        self.set_time_constant(params.time_constant_s)
        self.reset()

    def set_time_constant(self, time_constant_s: float) -> None:
        self._a_mean = 1.0 / (time_constant_s * self.rate_hz)

    def reset(self) -> None:
        """Back to the model's gain (1), statistics cleared: a new model, or switched on."""
        self.gain = self.inverse_gain = 1.0
        self._uu = self._uy = 0.0
        self._band_u.reset_to(0.0)
        self._band_y.reset_to(0.0)
        self._hold = self._hold_samples
        self.restart()

    def restart(self) -> None:
        """Keep the gain, start the band-pass again at the next sample (after a fault, a
        jump of command and measurement that is not motion)."""
        self._fresh = True

    def update(self, command_m: float, measured_m: float, clamped: bool) -> None:
        """One sample: ``command_m`` the last sample's trimmed command [m] (the stage has at
        least a sample of delay), ``measured_m`` this one's, ``clamped`` whether the last
        sample's output was clamped or slew-limited."""
        if self._fresh:                     # as if both had held these values forever
            self._fresh = False
            self._band_u.reset_to(command_m)
            self._band_y.reset_to(measured_m)
            self._hold = self._hold_samples
        lu = self._band_u.step(command_m)
        ly = self._band_y.step(measured_m)
        if clamped:
            self._hold = self._hold_samples
            return
        if self._hold > 0:
            self._hold -= 1
            return
        m = self._a_mean
        uu = self._uu + m * (lu * lu - self._uu)
        uy = self._uy + m * (lu * ly - self._uy)
        self._uu, self._uy = uu, uy
        if self.frozen or uu < self._min_uu:
            return
        g = uy / uu
        if g < GAIN_MIN:
            g = GAIN_MIN
        elif g > GAIN_MAX:
            g = GAIN_MAX
        self.gain, self.inverse_gain = g, 1.0 / g

    @property
    def excitation_m(self) -> float:
        """The band-passed command's rms [m] over the time constant."""
        return math.sqrt(self._uu)

    def state(self) -> tuple[Any, ...]:
        return (self.gain, self.frozen, self._fresh, self._hold, self._band_u.state,
                self._band_y.state, self._uu, self._uy)

    def restore(self, s: tuple[Any, ...]) -> None:
        (self.gain, self.frozen, self._fresh, self._hold, (self._band_u.s1, self._band_u.s2),
         (self._band_y.s1, self._band_y.s2), self._uu, self._uy) = s
        self.inverse_gain = 1.0 / self.gain
