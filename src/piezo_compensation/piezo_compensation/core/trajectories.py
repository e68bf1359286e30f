"""Reference waveforms, generated whole at the start of a run (never in the control path).

Conventions (StartTrajectory.srv): ``offset`` is the centre, ``amplitude`` half the
peak-to-peak of the largest cycle, in metres (or volts for open-loop voltage runs).
Every waveform starts at t = 0 of its run, sampled at ``rate_hz``.
"""


from collections.abc import Callable, Sequence

import numpy as np
from numpy import ndarray

KINDS = ('sine', 'triangle', 'multi_amplitude', 'steps', 'noise', 'table', 'hold')
DEFAULT_MULTI_LEVELS = (1.0, 0.8, 0.6, 0.4, 0.6, 0.8, 1.0)


def _n(duration_s: float, rate_hz: float) -> int:
    n = int(round(duration_s * rate_hz))
    if n <= 0:
        raise ValueError('duration_s must give at least one sample')
    if n > 50_000_000:
        raise ValueError('duration_s too long for a precomputed trajectory')
    return n


def triangle_unit(phase_cycles: ndarray) -> ndarray:
    """Triangle from -1 (at phase 0) to +1 (at phase 0.5) and back."""
    f = np.mod(phase_cycles, 1.0)
    return np.asarray(np.where(f < 0.5, -1.0 + 4.0 * f, 3.0 - 4.0 * f))


def _multi_amplitude(t: ndarray, amplitude: float, offset: float, frequency_hz: float,
                     levels: Sequence[float]) -> ndarray:
    lv = np.asarray(levels if len(levels) else DEFAULT_MULTI_LEVELS, float)
    cycle = np.minimum((frequency_hz * t).astype(int), len(lv) - 1)
    shape = 0.5 * (1.0 - np.cos(2 * np.pi * frequency_hz * t))
    return np.asarray(offset - amplitude + 2.0 * amplitude * lv[cycle] * shape)


def _steps(t: ndarray, offset: float, step_period_s: float, levels: Sequence[float]
           ) -> ndarray:
    lv = np.asarray(levels, float)
    if lv.size == 0 or not step_period_s > 0:
        raise ValueError('steps needs levels and step_period_s > 0')
    idx = np.minimum((t / step_period_s).astype(int), len(lv) - 1)
    return np.asarray(lv[idx] + offset)


def _noise(n: int, rate_hz: float, amplitude: float, offset: float, frequency_hz: float, seed: int
           ) -> ndarray:
    """Gaussian, 8th-order Butterworth band limit, scaled to std = amplitude."""
    if frequency_hz >= 0.5 * rate_hz:
        raise ValueError('noise band edge must be below the Nyquist frequency')
    # imported here: the loop process imports this module (run specs) without scipy
    from scipy import signal
    rng = np.random.default_rng(seed)
    sos = signal.butter(8, frequency_hz, fs=rate_hz, output='sos')
    w = signal.sosfilt(sos, rng.standard_normal(n + 2000))[2000:]
    return np.asarray(offset + amplitude * w / np.std(w))


def _table(samples: Sequence[float]) -> ndarray:
    x = np.asarray(samples, float)
    if x.size == 0 or not np.all(np.isfinite(x)):
        raise ValueError('table needs a non-empty list of finite samples')
    return np.array(x)                 # a copy


def generate(kind: str, rate_hz: float, duration_s: float = 1.0, amplitude: float = 0.0,
             offset: float = 0.0, frequency_hz: float = 1.0, step_period_s: float = 0.01,
             levels: Sequence[float] = (), samples: Sequence[float] = (), seed: int = 0
             ) -> ndarray:
    """Return the waveform as a float array of round(duration_s * rate_hz) samples."""
    if kind not in KINDS:
        raise ValueError(f"unknown trajectory kind '{kind}'; one of {', '.join(KINDS)}")
    vals = [rate_hz, duration_s, amplitude, offset, frequency_hz, step_period_s]
    if not np.all(np.isfinite(vals)):
        raise ValueError('trajectory parameters must be finite')
    if kind == 'table':
        return _table(samples)
    n = _n(duration_s, rate_hz)
    t = np.arange(n) / rate_hz
    if kind in ('sine', 'triangle', 'multi_amplitude', 'noise') and not frequency_hz > 0:
        raise ValueError('frequency_hz must be > 0')
    shapes: dict[str, Callable[[], ndarray]] = {
        'hold': lambda: np.full(n, float(offset)),
        'sine': lambda: offset + amplitude * np.sin(2 * np.pi * frequency_hz * t),
        'triangle': lambda: offset + amplitude * triangle_unit(frequency_hz * t),
        'multi_amplitude': lambda: _multi_amplitude(t, amplitude, offset, frequency_hz,
                                                    levels),
        'steps': lambda: _steps(t, offset, step_period_s, levels),
        'noise': lambda: _noise(n, rate_hz, amplitude, offset, frequency_hz, seed),
    }
    return shapes[kind]()
