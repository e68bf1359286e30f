"""Cross-coupling of a stage of several axes: identified from each axis' excitation run, and
taken off the feedforward of every axis (decoupling), without rclpy.

Model. Axis i's sensor reads y_i = m_i + sum_j H_ij(f) m_j, where m_j is axis j's own motion
and H_ij the coupling from j into i; at low frequency H_ij is the static share c_ij. So the
measured motion is y = M m with M the static matrix (1 on the diagonal). A controller that
wants y = r must make m = M^-1 r: that is the decoupling feedforward. It acts on the
feedforward only (``PreparedRun.feedforward_reference_m``); the feedback still compares
each axis' sensor with its own reference, so an error in M costs accuracy, never stability.

Identification (``identify``): in each run one axis is excited (band-limited noise) and the
others are held still at constant voltage, so what their sensors show beyond their own
creep drift is coupling. The static share is a least-squares fit of y_i against y_j with an
offset and a linear drift term; the frequency response is Welch's cross-spectral estimate
H_ij = P_ji / P_jj with its coherence (scipy, imported where it is used: the per-sample
side never needs it).

The dynamic part (``decoupled_references(..., dynamic=True)``) also takes off what the
frequency response adds beyond the static share, by FFT over the whole table (its linear
trend removed first, so a table that does not end where it began does not wrap).
"""

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy import ndarray


@dataclass(frozen=True)
class PairResponse:
    """Coupling from ``source`` into ``target`` over frequency (one-sided, Welch)."""

    source: str
    target: str
    frequencies_hz: tuple[float, ...]
    response: tuple[complex, ...]
    coherence: tuple[float, ...]

    def peak(self, max_hz: float, min_coherence: float = 0.5) -> tuple[float, float, float]:
        """(frequency [Hz], |response|, coherence) of the largest response below ``max_hz``
        (the excitation's band) where the coherence is at least ``min_coherence``: above the
        band, or where the other axis' motion is lost in its sensor noise, the estimate
        is noise (it read 28 % at 7.6 kHz for a 5 kHz excitation)."""
        f = np.asarray(self.frequencies_hz)
        h = np.abs(np.asarray(self.response))
        c = np.asarray(self.coherence)
        ok = (f > 0) & (f <= max_hz) & (c >= min_coherence)
        if not ok.any():
            return float('nan'), float('nan'), float('nan')
        i = int(np.flatnonzero(ok)[np.argmax(h[ok])])
        return float(f[i]), float(h[i]), float(c[i])

    def at(self, f_hz: ndarray) -> ndarray:
        """The response interpolated at ``f_hz`` (real and imaginary parts apart); beyond the
        measured band, its last value."""
        f = np.asarray(self.frequencies_hz)
        h = np.asarray(self.response)
        return np.asarray(np.interp(f_hz, f, h.real) + 1j * np.interp(f_hz, f, h.imag))


@dataclass(frozen=True)
class CouplingModel:
    """The static matrix (rows: the axis that sees the motion) and per-pair responses."""

    axes: tuple[str, ...]
    static: tuple[tuple[float, ...], ...]
    pairs: tuple[PairResponse, ...] = field(default=())

    def matrix(self) -> ndarray:
        return np.array(self.static, float)

    def as_values(self) -> dict[str, object]:
        """Flat parameter values (a parameter file's ``coupling.*``)."""
        return {'coupling.axes': list(self.axes),
                'coupling.static': [float(x) for row in self.static for x in row]}

    @classmethod
    def from_values(cls, values: Mapping[str, Any]) -> 'CouplingModel':
        axes = tuple(str(a) for a in values['coupling.axes'])
        flat = [float(x) for x in values['coupling.static']]
        n = len(axes)
        if len(flat) != n * n:
            raise ValueError(f'coupling.static holds {len(flat)} values for {n} axes')
        return cls(axes, tuple(tuple(flat[i * n:(i + 1) * n]) for i in range(n)))


# The static share is fitted in this band: above the creep of axes that were just moved
# (both axes creep alike after a step, and the held axis' creep then correlates with the
# excited one's), below the modes (broadband noise also drives the coupling's resonant
# part). Fitted over the whole band the simulated stage's 2.2 % read 2.67 %, low-passed
# alone 2.83 %. The filter's own start and end (EDGE_S each) are left out of the fit.
STATIC_BAND_HZ = (10.0, 200.0)
EDGE_S = 0.1


def static_share(source_m: ndarray, target_m: ndarray, rate_hz: float,
                 band_hz: tuple[float, float] = STATIC_BAND_HZ) -> float:
    """Least-squares share of ``source_m`` in ``target_m``, both band-passed to ``band_hz``
    first (zero phase; see ``STATIC_BAND_HZ``); the record must be longer than 0.5 s."""
    from scipy import signal  # identification only: never the per-sample side
    edge = int(EDGE_S * rate_hz)
    if len(source_m) != len(target_m) or len(source_m) < 5 * edge:
        raise ValueError(f'two records of one length, at least {5 * edge} samples, are needed')
    sos = signal.butter(4, band_hz, btype='bandpass', fs=rate_hz, output='sos')
    y = signal.sosfiltfilt(sos, np.asarray(target_m, float))[edge:-edge]
    x = signal.sosfiltfilt(sos, np.asarray(source_m, float))[edge:-edge]
    return float(np.dot(x, y) / np.dot(x, x))


def pair_response(source: str, target: str, source_m: ndarray, target_m: ndarray,
                  rate_hz: float, segment: int = 4096) -> PairResponse:
    """Welch estimate of the coupling from ``source`` into ``target`` (detrended)."""
    from scipy import signal  # identification only: never the per-sample side
    x = signal.detrend(np.asarray(source_m, float))
    y = signal.detrend(np.asarray(target_m, float))
    n = min(segment, len(x))
    f, pxx = signal.welch(x, rate_hz, nperseg=n)
    _, pxy = signal.csd(x, y, rate_hz, nperseg=n)
    _, coh = signal.coherence(x, y, rate_hz, nperseg=n)
    h = pxy / np.where(pxx > 0, pxx, np.inf)
    return PairResponse(source, target, tuple(float(v) for v in f),
                        tuple(complex(v) for v in h), tuple(float(v) for v in coh))


def identify(axes: Sequence[str], runs: Mapping[str, Mapping[str, ndarray]], rate_hz: float
             ) -> CouplingModel:
    """``runs[j][i]``: axis i's measured displacement [m] while axis j was excited (every
    axis of the stage in each run). Returns the static matrix and every pair's response."""
    n = len(axes)
    m = np.eye(n)
    pairs = []
    for j, src in enumerate(axes):
        if src not in runs:
            raise ValueError(f'no excitation run of axis {src!r}')
        run = runs[src]
        for i, tgt in enumerate(axes):
            if i == j:
                continue
            if tgt not in run:
                raise ValueError(f'the run of axis {src!r} holds no record of axis {tgt!r}')
            m[i, j] = static_share(run[src], run[tgt], rate_hz)
            pairs.append(pair_response(src, tgt, run[src], run[tgt], rate_hz))
    return CouplingModel(tuple(axes), tuple(tuple(float(x) for x in row) for row in m),
                         tuple(pairs))


def decoupled_references(tables: Mapping[str, ndarray], model: CouplingModel, rate_hz: float,
                         dynamic: bool = False, periodic: bool = False) -> dict[str, ndarray]:
    """What each axis' feedforward should track so that the sensors read ``tables``:
    M^-1 r over the axes that have a table (an axis without one is taken as still: its
    coupling into the others is then a constant, which the feedback removes). ``dynamic``
    also takes off what the pairs' responses add beyond their static share; ``periodic``:
    the tables are one period of what repeats, so that FFT is taken as it is, circularly."""
    axes = [a for a in model.axes if a in tables]
    unknown = [a for a in tables if a not in model.axes]
    if unknown:
        raise ValueError(f'the coupling model knows no axis {unknown}')
    idx = [model.axes.index(a) for a in axes]
    m = model.matrix()[np.ix_(idx, idx)]
    r = np.vstack([np.asarray(tables[a], float) for a in axes])
    d = np.linalg.solve(m, r)
    if dynamic and model.pairs:
        d = d - _dynamic_excess(axes, r, model, rate_hz, periodic)
    return {a: d[k] for k, a in enumerate(axes)}


def decoupled_periods(periods: Mapping[str, ndarray], drifts_m_per_sample: Mapping[str, float],
                      model: CouplingModel, rate_hz: float, dynamic: bool = False
                      ) -> dict[str, tuple[ndarray, float]]:
    """A learning run's decoupling. Each axis' table is its period P repeated on a ramp of
    slope d (a raster's slow axis; 0 elsewhere): since M^-1 is linear, M^-1 (P + d k) =
    M^-1 P + (M^-1 d) k, so per axis one period of what its feedforward tracks and the
    slope that ramp adds beyond d [m/sample]. The dynamic part is taken on the periods,
    circularly; the ramp sees only the static share (its response beyond that is a
    constant, which the feedback removes)."""
    ff = decoupled_references(periods, model, rate_hz, dynamic, periodic=True)
    slopes = {a: np.array([float(drifts_m_per_sample.get(a, 0.0))]) for a in periods}
    ramp = decoupled_references(slopes, model, rate_hz)
    return {a: (ff[a], float(ramp[a][0] - slopes[a][0])) for a in periods}


def _dynamic_excess(axes: Sequence[str], r: ndarray, model: CouplingModel, rate_hz: float,
                    periodic: bool = False) -> ndarray:
    """Per axis, the coupled motion the responses add beyond the static shares (to first
    order: the other axes' references through H_ij - c_ij)."""
    n = r.shape[1]
    f = np.fft.rfftfreq(n, 1.0 / rate_hz)
    trend = np.zeros(n) if periodic else np.linspace(0.0, 1.0, n)
    out = np.zeros_like(r)
    pos = {a: k for k, a in enumerate(axes)}
    m = model.matrix()
    for p in model.pairs:
        if p.source not in pos or p.target not in pos:
            continue
        j, i = pos[p.source], pos[p.target]
        c = m[model.axes.index(p.target), model.axes.index(p.source)]
        x = r[j] - r[j][0] - (r[j][-1] - r[j][0]) * trend
        excess = np.fft.irfft((p.at(f) - c) * np.fft.rfft(x), n)
        out[i] += excess
    return out
