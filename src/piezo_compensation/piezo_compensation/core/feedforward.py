"""Two-degree-of-freedom tracking: a stable inverse of the vibration model with preview.

Why: the plant of eq. 8 has non-minimum-phase zeros and lags 12.6 deg at 100 Hz, so
feedback alone leaves several % e_rms at 50-100 Hz. A feedforward u_ff = F r with
F ~ G^-1 (in parallel with PI + notch, before the inverse P-I) removes most of it:
y = G (F r + N C e) -> e ~ 0 when G F = 1.

Design (stable inversion by frequency sampling, the non-causal equivalent of ZPETC):
G_d(e^jw) is the discrete plant the controller sees (ZOH + one sample of computation
delay, ``design.plant``). On an N-point grid, H(w) = W(w) / G_d(e^jw), where W is 1 up to
``cutoff_hz`` and falls with a raised cosine to 0 at ``stop_hz``. Its inverse FFT is the
impulse response of a stable, non-causal inverse (the NMP zeros become anti-causal
terms); it is truncated to lags -P..P (P = preview samples), tapered at the ends and
scaled to unity DC gain. F never drives the resonance: W = 0 from ``stop_hz`` up (below
the notch frequency), and the taps' whole response is bounded by ``max_gain`` (returned,
and checked by the tests on the truncated filter).

Use: trajectories known ahead get u_ff by one convolution of the whole run (exact preview,
``apply``); a streamed setpoint goes through :class:`PreviewFir`, which delays the
reference by P samples (a documented latency) so that the same taps become causal.
"""

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy import ndarray

if TYPE_CHECKING:                 # the design side (python-control) only where it is used
    from .models import VibrationModel


@dataclass(frozen=True)
class InverseFir:
    taps: tuple[float, ...]  # h[-P..P]: u_ff[k] = sum_m h[m] r[k - m]
    rate_hz: float
    cutoff_hz: float
    stop_hz: float
    max_gain: float          # max |F(e^jw)| of the truncated taps
    model_fit_error: float   # max |G_d F - W| over the band where W > 0 (truncation error)

    @property
    def preview_samples(self) -> int:
        return (len(self.taps) - 1) // 2


def _taper(f_hz: ndarray, cutoff_hz: float, stop_hz: float) -> ndarray:
    w = np.ones_like(f_hz)
    band = (f_hz > cutoff_hz) & (f_hz < stop_hz)
    w[band] = 0.5 * (1 + np.cos(np.pi * (f_hz[band] - cutoff_hz) / (stop_hz - cutoff_hz)))
    w[f_hz >= stop_hz] = 0.0
    return w


def design_inverse_fir(model: 'VibrationModel', rate_hz: float, preview_samples: int = 40,
                       cutoff_hz: float = 800.0, stop_hz: float = 1400.0, n_fft: int = 8192
                       ) -> InverseFir:
    """Taps of a stable inverse of ``model`` (a VibrationModel) at ``rate_hz``."""
    # imported here: applying the taps (the loop process) needs numpy only
    from . import design
    if not 0 < cutoff_hz < stop_hz < 0.5 * rate_hz:
        raise ValueError('need 0 < cutoff_hz < stop_hz < rate_hz / 2')
    if not 1 <= preview_samples <= n_fft // 4:
        raise ValueError('preview_samples must be in 1..n_fft/4')
    f = np.fft.rfftfreq(n_fft, 1.0 / rate_hz)
    g = design.plant_response(model, f, rate_hz)
    w = _taper(f, cutoff_hz, stop_hz)
    h_circ = np.fft.irfft(w / g, n_fft)
    p = preview_samples
    taps = np.concatenate([h_circ[-p:], h_circ[:p + 1]])      # lags -P..P
    taper = np.ones(2 * p + 1)
    edge = max(1, p // 4)                                     # Tukey ends against ringing
    ramp = 0.5 * (1 - np.cos(np.pi * (np.arange(edge) + 1) / (edge + 1)))
    taper[:edge], taper[-edge:] = ramp, ramp[::-1]
    taps = taps * taper
    taps = taps / taps.sum()                                  # unity DC gain exactly
    resp = frequency_response(taps, f, rate_hz)
    in_band = w > 0
    fit = float(np.max(np.abs(g[in_band] * resp[in_band] - w[in_band])))
    return InverseFir(tuple(float(t) for t in taps), float(rate_hz), float(cutoff_hz),
                      float(stop_hz), float(np.max(np.abs(resp))), fit)


def frequency_response(taps: Sequence[float] | ndarray, f_hz: ndarray, rate_hz: float) -> ndarray:
    """F(e^jw) of taps h[-P..P] (non-causal: lag m multiplies e^{-jwm})."""
    taps = np.asarray(taps, float)
    p = (len(taps) - 1) // 2
    m = np.arange(-p, p + 1)
    w = 2 * np.pi * np.asarray(f_hz)[:, None] / rate_hz
    return np.asarray(np.exp(-1j * w * m[None, :]) @ taps)


def periodic_response(taps: Sequence[float] | ndarray, n: int) -> ndarray:
    """F at the bins of an n-point rfft, for taps h[-P..P] acting on an n-periodic signal.

    The taps are folded onto one period (lag m adds to index m mod n) and transformed: on a
    periodic signal the filter is a circular convolution with the folded taps, so this is
    exact, equals ``frequency_response`` at the bins, and costs one FFT of n instead of a
    (bins x taps) matrix (for 1601 plant taps and a 20 000-sample period, 256 MB)."""
    t = np.asarray(taps, float)
    p = (len(t) - 1) // 2
    folded = np.zeros(n)
    np.add.at(folded, np.arange(-p, p + 1) % n, t)
    return np.fft.rfft(folded)


def apply(taps: Sequence[float], reference_m: ndarray, before_m: float | None = None,
          after_m: float | None = None) -> ndarray:
    """u_ff for a whole reference known ahead (exact preview); the reference is taken as
    constant at ``before_m`` (default its first value) before and at its last value after."""
    r = np.asarray(reference_m, float)
    t = np.asarray(taps, float)
    p = (len(t) - 1) // 2
    r0 = r[0] if before_m is None else before_m
    r1 = r[-1] if after_m is None else after_m
    padded = np.concatenate([np.full(p, r0), r, np.full(p, r1)])
    return np.convolve(padded, t, mode='valid')


def validate_taps(taps: list[float], max_abs_tap: float = 50.0) -> None:
    """Raise ValueError unless ``taps`` can be used: odd length, finite, bounded, DC 1."""
    n = len(taps)
    if n < 1 or n % 2 == 0 or n > 4001:
        raise ValueError(f'two_dof.fir_taps needs an odd number of taps (1..4001), got {n}')
    if not all(isinstance(t, float) and math.isfinite(t) for t in taps):
        raise ValueError('two_dof.fir_taps must be finite numbers')
    if max(abs(t) for t in taps) > max_abs_tap:
        raise ValueError(f'two_dof.fir_taps: a tap exceeds {max_abs_tap:g} (unbounded inverse?)')
    if abs(sum(taps) - 1.0) > 1e-3:
        raise ValueError(f'two_dof.fir_taps must sum to 1 (unity DC gain), sum {sum(taps):.6g}')


class PreviewFir:
    """Streaming form for setpoints: delays the reference by P samples, so the taps are
    causal. ``step(r)`` returns (r[k-P], u_ff[k-P]). Ring buffer, no allocation per sample
    (a plain loop over 2P+1 taps: 7.5 us for P = 80 here, `make bench`)."""

    __slots__ = ('taps', 'n', 'p', 'buf', 'i')

    def __init__(self, taps: Sequence[float], initial_m: float = 0.0) -> None:
        self.taps = [float(t) for t in taps]
        self.n = len(self.taps)
        self.p = (self.n - 1) // 2
        self.buf = [float(initial_m)] * self.n
        self.i = 0

    def reset(self, value_m: float) -> None:
        for j in range(self.n):
            self.buf[j] = value_m

    def state(self) -> tuple[tuple[float, ...], int]:
        """(the last n references, the write index)."""
        return (tuple(self.buf), self.i)

    def restore(self, state: tuple[tuple[float, ...], int]) -> None:
        if len(state[0]) != self.n:
            raise ValueError(f'a preview state of {len(state[0])} samples for {self.n} taps')
        self.buf, self.i = list(state[0]), state[1]

    def step(self, r: float) -> tuple[float, float]:
        buf, n, taps = self.buf, self.n, self.taps
        i = self.i
        buf[i] = r
        acc = 0.0
        j = i
        for t in taps:              # u_ff = sum_i taps[i] * r[k - i]
            acc += t * buf[j]
            j -= 1
            if j < 0:
                j = n - 1
        d = i - self.p
        delayed = buf[d if d >= 0 else d + n]
        self.i = i + 1 if i + 1 < n else 0
        return delayed, acc
