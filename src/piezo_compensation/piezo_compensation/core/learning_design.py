"""The learning filter of a run, from the loop model at the rate in use (``learning``'s
docstring says what it is for): T(f) of the loop from the reference to the measurement, the
filter Q L = 1/T on a period's harmonics, the cut, and the periods to settle after an update.

Apart from ``learning`` because it is the design side: it uses scipy, and is computed where
the run is asked for (the node, or a local control loop), never in the real-time loop
process, which receives the finished ``LearningDesign`` with the run.
"""

import functools
import math

import numpy as np
from numpy import ndarray
from scipy import signal

from . import feedforward
from .chain import ChainConfig
from .lag import lag_biquad_coefficients
from .lead import lead_biquad_coefficients
from .learning import LearningDesign, LearningSettings
from .notch import biquad_coefficients

MAX_CUTOFF_PER_RATE = 0.45   # learning never reaches closer to Nyquist than this
MIN_LOOP_GAIN = 0.1          # |T| below this is not inverted: 1/|T| > 10 amplifies noise
SETTLE_SHARE = 0.02          # a table-change transient longer than this share of a period
TRANSIENT_LEVEL = 0.01       # ... counted where |impulse response| > 1 % of its peak


def loop_response(config: ChainConfig, taps: tuple[float, ...], two_dof: bool, f_hz: ndarray,
                  plant_taps: tuple[float, ...] | None = None) -> ndarray:
    """T(f): reference -> measurement of the loop (module docstring); G = 1/F without
    ``plant_taps``."""
    rate = config.rate_hz
    f_inv = feedforward.frequency_response(taps, f_hz, rate)
    g = 1.0 / f_inv if plant_taps is None else \
        feedforward.frequency_response(plant_taps, f_hz, rate)
    return _closed_loop(config, f_inv, g, two_dof, np.asarray(f_hz, float))


def _controller_response(config: ChainConfig, f_hz: ndarray) -> tuple[ndarray, ndarray]:
    """(notch N, C = lag * PI * lead * N) at ``f_hz``, the PI on the gains it runs with in
    this loop (``ChainConfig.pi_gains``); C is 1e12 at DC (the integrator)."""
    rate = config.rate_hz
    z = np.exp(2j * np.pi * f_hz / rate)
    n = np.ones_like(z)
    if config.notch_enabled:
        b0, b1, b2, a1, a2 = biquad_coefficients(config.notch, rate)
        _, n = signal.freqz([b0, b1, b2], [1.0, a1, a2], worN=f_hz, fs=rate)
    c = n
    if config.lead_enabled:
        b0, b1, b2, a1, a2 = lead_biquad_coefficients(config.lead, rate)
        c = n * signal.freqz([b0, b1, b2], [1.0, a1, a2], worN=f_hz, fs=rate)[1]
    if config.lag_enabled:
        b0, b1, b2, a1, a2 = lag_biquad_coefficients(config.lag, rate)
        c = c * signal.freqz([b0, b1, b2], [1.0, a1, a2], worN=f_hz, fs=rate)[1]
    with np.errstate(divide='ignore', invalid='ignore'):
        kp, ki = config.pi_gains(True)
        c = (kp + ki / (rate * (z - 1.0))) * c      # PI (fwd Euler) * the rest
    c[f_hz == 0] = 1e12
    return n, c


def _closed_loop(config: ChainConfig, f_inv: ndarray, g: ndarray, two_dof: bool,
                 f_hz: ndarray) -> ndarray:
    """T = G (C + F_2dof) / (1 + G C); open loop: G F (2-DOF) or G N."""
    n, c = _controller_response(config, f_hz)
    if not config.feedback_enabled:
        return np.asarray(g * f_inv if two_dof else g * n)
    with np.errstate(divide='ignore', invalid='ignore', over='ignore'):
        t = g * (c + (f_inv if two_dof else 0.0)) / (1.0 + g * c)
    t[f_hz == 0] = 1.0            # the integrator: no error at DC
    return np.asarray(t)


def learning_config(config: ChainConfig) -> ChainConfig:
    """The loop a learning run plays once it learns: without the lag
    (``CompensationChain.bypass_lag`` says why)."""
    return config.with_(lag_enabled=False)


def observed_ratio(config: ChainConfig, f_inv: ndarray, g: ndarray, f_hz: ndarray
                   ) -> ndarray | None:
    """S / S_lag on ``f_hz``: what turns the error of a period played with the lag into
    the error the loop without it would have had; None when the two loops are one.

    Why this is all: with y = T (r + u) + S d (d the periodic rest: hysteresis residual,
    creep), e = r - y, and 1 - T = S (1 - G F_2dof) for either loop, the reference's part
    cancels and e_learn = (S / S_lag) e_lag exactly, for the same r, d and u = 0."""
    if not (config.lag_enabled and config.feedback_enabled):
        return None
    _, c_lag = _controller_response(config, f_hz)
    _, c = _controller_response(learning_config(config), f_hz)
    with np.errstate(divide='ignore', invalid='ignore', over='ignore'):
        ratio = (1.0 + g * c_lag) / (1.0 + g * c)
    ratio[f_hz == 0] = 1.0        # both integrate: no error at DC in either
    return np.asarray(ratio)


def learning_design(config: ChainConfig, taps: tuple[float, ...], two_dof: bool, n: int,
                    settings: LearningSettings) -> LearningDesign:
    """The filter, the cut and the settling of a learning run of period ``n`` on the loop
    ``config`` (the one a run seen once plays: a learning run observes with it first)."""
    rate = config.rate_hz
    f = np.fft.rfftfreq(n, 1.0 / rate)
    plant = settings.plant_taps if settings.has_plant_model else None
    f_inv = feedforward.periodic_response(taps, n)
    g = 1.0 / f_inv if plant is None else feedforward.periodic_response(plant, n)
    observed = observed_ratio(config, f_inv, g, f)
    config = learning_config(config)
    t = _closed_loop(config, f_inv, g, two_dof, f)
    cut = min(settings.cutoff_hz, MAX_CUTOFF_PER_RATE * rate)
    if plant is None and not two_dof:
        # Without a plant model, one degree of freedom: T's gain falls beyond the feedback's
        # bandwidth, where 1/T of a model G = 1/F amplifies every error of the model; learn
        # only up to where |T| first falls under -3 dB.
        below = np.flatnonzero((f > 0) & (np.abs(t) < 1 / math.sqrt(2)))
        if len(below):
            cut = min(cut, float(f[below[0]]))
    keep = (f <= cut) & (np.abs(t) >= MIN_LOOP_GAIN)
    ql = np.zeros(len(f), complex)
    ql[keep] = 1.0 / t[keep]
    span = transient_samples(config, taps, two_dof, plant)
    settle = 0 if span <= SETTLE_SHARE * n else math.ceil(span / n)
    return LearningDesign(ql, float(f[keep].max()) if keep.any() else 0.0, span, settle,
                          None if observed is None else np.where(keep, observed, 0.0))


@functools.lru_cache(maxsize=8)
def transient_samples(config: ChainConfig, taps: tuple[float, ...], two_dof: bool,
                      plant_taps: tuple[float, ...] | None) -> int:
    """Samples from the first to the last lag where the loop's impulse response (reference
    -> measurement) exceeds ``TRANSIENT_LEVEL`` of its peak: how long a change of table
    takes to play out (the 2-DOF preview ahead of it, the loop's ringing after). Cached: it
    depends on the settings only, and a learning run starts between two ticks of the fast
    loop (2-5 ms for the 16 384-point response at 20 kHz)."""
    span = len(taps) + (0 if plant_taps is None else len(plant_taps))
    m = 1 << max(12, int(4 * span + 2 * config.rate_hz / 10.0).bit_length())   # >= 0.2 s
    f = np.fft.rfftfreq(m, 1.0 / config.rate_hz)
    f_inv = feedforward.periodic_response(taps, m)
    g = 1.0 / f_inv if plant_taps is None else feedforward.periodic_response(plant_taps, m)
    h = np.fft.irfft(_closed_loop(config, f_inv, g, two_dof, f), m)
    big = np.flatnonzero(np.abs(h) > TRANSIENT_LEVEL * np.abs(h).max())
    lags = np.where(big < m // 2, big, big - m)
    return int(lags.max() - lags.min() + 1)
