"""Vibration model identification from band-limited white-noise records (paper §4.2).

The paper used MATLAB's System Identification Toolbox; we use a documented
frequency-domain least-squares fit, because no maintained Python package fits a
continuous-time zero/pole model to a measured frequency response:

1. H1 estimate of the frequency response u -> y from Welch cross/auto spectra (scipy),
   with the magnitude-squared coherence as a quality weight;
2. the known loop delay (one sample of computation plus half a sample of zero-order hold)
   is divided out, so the rational model describes the stage, not the controller;
3. Sanathanan-Koerner iterations: linear least squares on N(s) - H D(s) = 0, reweighted by
   1/|D_prev(s)|, with s scaled by the top of the fit band for conditioning; unstable
   poles are reflected into the left half-plane.

Fit quality: 100 * ||H - H_model|| / ||H|| over the fit band [%].
"""

import math
from dataclasses import dataclass

import numpy as np
from numpy import ndarray
from scipy import signal

from .models import VibrationModel


@dataclass
class VibrationFit:
    model: VibrationModel
    fit_error_pct: float
    f_hz: np.ndarray
    measured: np.ndarray        # delay-removed H1 estimate
    modelled: np.ndarray
    coherence: np.ndarray
    removed_delay_s: float


def frequency_response(u: ndarray, y: ndarray, rate_hz: float, nperseg: int = 4096
                       ) -> tuple[ndarray, ndarray, ndarray]:
    """H1 = Pyu / Puu and coherence, Hann-windowed Welch averages."""
    u = np.asarray(u, float) - np.mean(u)
    y = np.asarray(y, float) - np.mean(y)
    nper = min(nperseg, len(u) // 4)
    f, puu = signal.welch(u, fs=rate_hz, nperseg=nper)
    _, puy = signal.csd(u, y, fs=rate_hz, nperseg=nper)
    _, coh = signal.coherence(u, y, fs=rate_hz, nperseg=nper)
    with np.errstate(divide='ignore', invalid='ignore'):
        h = puy / puu
    return f, h, coh


def fit_rational(f_hz: ndarray, h: ndarray, n_zeros: int, n_poles: int,
                 weight: ndarray | None = None, iterations: int = 30
                 ) -> tuple[ndarray, ndarray, float]:
    """Continuous-time N(s)/D(s) (D monic) fitted to h at f_hz by SK iterations."""
    s_scale = 2 * math.pi * float(np.max(f_hz))
    s = 2j * math.pi * np.asarray(f_hz) / s_scale
    w = np.ones(len(s)) if weight is None else np.asarray(weight, float)
    d_prev = np.ones(len(s), complex)
    for _ in range(iterations):
        wk = w / np.abs(d_prev)
        cols = [s ** i for i in range(n_zeros + 1)] + [-h * s ** i for i in range(n_poles)]
        a = np.column_stack(cols) * wk[:, None]
        rhs = h * s ** n_poles * wk
        a_ri = np.vstack([a.real, a.imag])
        rhs_ri = np.concatenate([rhs.real, rhs.imag])
        theta = np.linalg.lstsq(a_ri, rhs_ri, rcond=None)[0]
        num = theta[:n_zeros + 1][::-1]
        den = np.concatenate([[1.0], theta[n_zeros + 1:][::-1]])
        # reflect unstable poles: the stage is stable, an unstable fit is a fitting artefact
        roots = np.roots(den)
        roots = np.where(roots.real > 0, -np.conj(roots), roots)
        den = np.real(np.poly(roots))
        d_prev = np.polyval(den, s)
    # undo the frequency scaling: p_true = p * s_scale
    zeros = np.roots(num) * s_scale
    poles = np.roots(den) * s_scale
    # gain: leading coefficient of N(s/s_scale)/D(s/s_scale) in true s
    gain = float(num[0]) * s_scale ** (n_poles - n_zeros)
    return zeros, poles, gain


def _evaluate(zeros: tuple[complex, ...],
              poles: tuple[complex, ...], gain: float, f_hz: ndarray
              ) -> ndarray:
    s = 2j * math.pi * np.asarray(f_hz)
    num = np.prod([s - z for z in zeros], axis=0) if len(zeros) else np.ones_like(s)
    den = np.prod([s - p for p in poles], axis=0)
    return np.asarray(gain * num / den)


def _tidy(roots: ndarray) -> tuple[complex, ...]:
    """Make conjugate pairs exact and real roots real, so the model prints cleanly."""
    out = []
    for r in roots:
        if abs(r.imag) < 1e-6 * max(1.0, abs(r)):
            out.append(complex(r.real, 0.0))
        elif r.imag > 0:
            out += [complex(r.real, r.imag), complex(r.real, -r.imag)]
    return tuple(out)


def identify_vibration(u: ndarray, y: ndarray, rate_hz: float, n_zeros: int = 5, n_poles: int = 5,
                       f_max_hz: float = 3500.0, f_min_hz: float = 20.0,
                       delay_samples: float = 1.5, nperseg: int = 4096) -> VibrationFit:
    """Fit a continuous model u -> y (both in metres) of the chosen order."""
    u, y = np.asarray(u, float), np.asarray(y, float)
    if u.shape != y.shape or len(u) < 4 * 256:
        raise ValueError('u and y must be equal-length records of at least 1024 samples')
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
        raise ValueError('records contain NaN or inf')
    f, h, coh = frequency_response(u, y, rate_hz, nperseg)
    band = (f >= f_min_hz) & (f <= f_max_hz)
    if band.sum() < 2 * (n_zeros + n_poles):
        raise ValueError('too few frequency points in the fit band; record longer')
    delay_s = delay_samples / rate_hz
    hb = h[band] * np.exp(2j * math.pi * f[band] * delay_s)
    z_raw, p_raw, gain = fit_rational(f[band], hb, n_zeros, n_poles, weight=coh[band])
    zeros, poles = _tidy(z_raw), _tidy(p_raw)
    model_h = _evaluate(zeros, poles, gain, f[band])
    err = 100.0 * float(np.linalg.norm(hb - model_h) / np.linalg.norm(hb))
    # the delay goes with the model: the loop's response is G(jw) e^(-jw delay_s), which the
    # design uses as it is (design.plant_response)
    model = VibrationModel(zeros, poles, gain, normalise_dc=False, delay_s=delay_s)
    return VibrationFit(model, err, f[band], hb, model_h, coh[band], delay_s)
