"""Scans of a stage of several axes: raster, Lissajous and a table per axis, generated whole
before the first sample, one array per axis of the same length (no rclpy, no scipy).

Conventions. A raster's fast axis makes one trace and one retrace per period of
``line_rate_hz`` (a "line pair"; ``lines`` of them), starting at the low end of its span;
the slow axis moves one line per period, up its span from its low end. ``*_span_m`` is the
whole extent of an axis (peak to peak), ``*_centre_m`` its middle.

The fast axis' turnarounds are rounded so the loop can follow them: a triangle's velocity
reverses at constant acceleration over ``1 - linear_fraction`` of each half period, so
position is continuous with its first derivative, and the middle ``linear_fraction`` of
every trace and retrace is exactly linear (``RasterScan.linear_mask``: the part an image is
taken from). A sine fast axis has no linear part in that sense: its mask is the same middle
share of each half period. The slow axis either steps (``staircase``, each step a half
cosine across the turnaround between a retrace and the next trace, so it never moves during
the linear part of either; the first line's step comes from a pitch below the area, and the
table ends inside a step towards a line past it) or climbs continuously (``ramp``).
"""

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy import ndarray

FAST_SHAPES = ('triangle', 'sine')
SLOW_SHAPES = ('staircase', 'ramp')
MAX_SAMPLES = 20_000_000
# The local slope of the hysteresis on a minor loop reaches ~1.5 x the major loop's mean
# volts per metre (the simulated stage; a real stack alike): the slew check's margin.
SLEW_MARGIN = 1.5


def _finite_positive(name: str, value: float) -> float:
    if not (math.isfinite(value) and value > 0.0):
        raise ValueError(f'{name} must be finite and > 0, not {value!r}')
    return float(value)


@dataclass(frozen=True)
class RasterScan:
    """A raster (module docstring); ``generate`` gives its tables."""

    fast_axis: str
    slow_axis: str
    fast_span_m: float
    slow_span_m: float
    fast_centre_m: float
    slow_centre_m: float
    lines: int
    line_rate_hz: float
    fast_shape: str = 'triangle'
    slow_shape: str = 'staircase'
    linear_fraction: float = 0.8

    def validated(self, rate_hz: float) -> 'RasterScan':
        if self.fast_axis == self.slow_axis:
            raise ValueError(f'the fast and the slow axis must differ (both {self.fast_axis!r})')
        if self.fast_shape not in FAST_SHAPES:
            raise ValueError(f'fast_shape {self.fast_shape!r}: one of {", ".join(FAST_SHAPES)}')
        if self.slow_shape not in SLOW_SHAPES:
            raise ValueError(f'slow_shape {self.slow_shape!r}: one of {", ".join(SLOW_SHAPES)}')
        for name in ('fast_span_m', 'slow_span_m', 'line_rate_hz'):
            _finite_positive(name, getattr(self, name))
        for name in ('fast_centre_m', 'slow_centre_m'):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f'{name} must be finite')
        if not 1 <= self.lines <= 100_000:
            raise ValueError(f'lines must be 1..100000, not {self.lines}')
        if not 0.2 <= self.linear_fraction <= 0.95:
            raise ValueError(f'linear_fraction must be 0.2..0.95, not {self.linear_fraction}')
        n = self.period_samples(rate_hz)
        if n * self.lines > MAX_SAMPLES:
            raise ValueError(f'{n * self.lines} samples: longer than a precomputed scan may be '
                             f'({MAX_SAMPLES})')
        return self

    def period_samples(self, rate_hz: float) -> int:
        """Samples of one line pair (a trace and a retrace); a whole, even number."""
        exact = rate_hz / _finite_positive('line_rate_hz', self.line_rate_hz)
        n = int(round(exact / 2.0)) * 2
        if abs(exact - n) > 1e-6 * exact:
            raise ValueError(f'line_rate_hz {self.line_rate_hz:g} Hz needs an even, whole number '
                             f'of samples per line pair at {rate_hz:g} Hz (rate_hz / line_rate_hz '
                             f'= {exact:.6g}); e.g. {rate_hz / max(n, 8):g} Hz')
        if n < 16:
            raise ValueError(f'line_rate_hz {self.line_rate_hz:g} Hz leaves {n} samples per '
                             f'line pair at {rate_hz:g} Hz (16 at least)')
        return n

    def generate(self, rate_hz: float) -> dict[str, ndarray]:
        """{fast_axis: table, slow_axis: table} [m], ``lines`` line pairs."""
        self.validated(rate_hz)
        n = self.period_samples(rate_hz)
        phase = (np.arange(n * self.lines) % n) / n        # 0..1 within each line pair
        line = np.arange(n * self.lines) // n
        fast = self.fast_centre_m + 0.5 * self.fast_span_m * self.fast_unit(phase)
        return {self.fast_axis: fast, self.slow_axis: self._slow(phase, line)}

    def fast_unit(self, phase: ndarray) -> ndarray:
        """The fast axis' shape from -1 (phase 0) to +1 (phase 0.5) and back."""
        if self.fast_shape == 'sine':
            return -np.cos(2.0 * np.pi * phase)
        return rounded_triangle(phase, 1.0 - self.linear_fraction)

    def one_period(self, rate_hz: float) -> ndarray:
        """The fast axis' table of one line pair [m] (what a learning run repeats)."""
        n = self.period_samples(rate_hz)
        return self.fast_centre_m + 0.5 * self.fast_span_m * self.fast_unit(np.arange(n) / n)

    def _slow(self, phase: ndarray, line: ndarray) -> ndarray:
        low = self.slow_centre_m - 0.5 * self.slow_span_m
        if self.slow_shape == 'ramp':
            return np.asarray(low + self.slow_span_m * (line + phase) / self.lines)
        # Each line begins with a step up, the first one too (from a pitch below the area):
        # every line pair is then the same step on a ramp of one pitch a period, which a
        # learning run of the slow axis learns as a period and a drift (``slow_period``).
        pitch = self._pitch_m()
        return np.asarray(low + pitch * (line - 1 + self._step(phase)))

    def _pitch_m(self) -> float:
        return self.slow_span_m / max(self.lines - 1, 1)

    def _step(self, phase: ndarray) -> ndarray:
        """0 -> 1 across the turnaround at phase 0 (the previous retrace's end, phase -> 1,
        and this trace's start), a fifth of either half left before the linear parts.
        Centred on the turnaround and not inside its second half alone: a step twice as
        long puts less of itself near the resonances, where neither the feedback nor
        learning act; the learned 100 Hz raster's slow axis, 0.024 % of its span with the
        shorter step, is 0.016 % with this one."""
        half = 0.8 * 0.25 * (1.0 - self.linear_fraction)     # of a turnaround's half
        p = np.where(phase >= 0.5, phase - 1.0, phase)          # -0.5 .. 0.5 about phase 0
        s = 0.5 * (1.0 - np.cos(np.pi * np.clip((p + half) / (2.0 * half), 0.0, 1.0)))
        return np.where(phase >= 0.5, 1.0 + s, s)

    def slow_period(self, rate_hz: float) -> tuple[ndarray, float]:
        """The slow axis as a learning run plays it: one period [m] and the drift
        [m/sample] under it, so that period k of the table is ``one + drift * (k n + i)``."""
        n = self.period_samples(rate_hz)
        phase = np.arange(n) / n
        low = self.slow_centre_m - 0.5 * self.slow_span_m
        if self.slow_shape == 'ramp':
            return np.full(n, low), self.slow_span_m / (self.lines * n)
        pitch = self._pitch_m()
        drift = pitch / n
        return low + pitch * (self._step(phase) - 1.0) - drift * np.arange(n), drift

    def linear_mask(self, rate_hz: float) -> ndarray:
        """True on the samples of the middle ``linear_fraction`` of every trace and retrace."""
        n = self.period_samples(rate_hz)
        phase = (np.arange(n * self.lines) % n) / n
        half = np.mod(2.0 * phase, 1.0)                    # 0..1 within a trace or retrace
        edge = 0.5 * (1.0 - self.linear_fraction)
        return (half >= edge) & (half < 1.0 - edge)

    def trace_mask(self, rate_hz: float) -> ndarray:
        """True on the traces (the fast axis going up), False on the retraces."""
        n = self.period_samples(rate_hz)
        return (np.arange(n * self.lines) % n) < n // 2


def rounded_triangle(phase: ndarray, turnaround_share: float) -> ndarray:
    """A triangle from -1 (phase 0) to +1 (phase 0.5) whose velocity reverses at constant
    acceleration over ``turnaround_share`` of each half period around each extreme.

    Per half period (h from 0 to 1): a parabola over a = tau / 2 at each end, reaching the
    slope s at h = a, and a line between them at slope s, with s chosen so the whole half
    rises by 2: s (1 - 2 a) + 2 * s a / 2 = s (1 - a) = 2."""
    tau = float(turnaround_share)
    f = np.mod(np.asarray(phase, float), 1.0)
    up = f < 0.5
    h = np.where(up, 2.0 * f, 2.0 * f - 1.0)              # 0..1 within the half
    s = 2.0 / (1.0 - 0.5 * tau)
    a = tau / 2.0
    if a <= 0.0:
        rise = s * h
    else:
        acc = s / a                                        # reaches slope s at h = a
        lead = 0.5 * acc * h * h
        mid = 0.5 * acc * a * a + s * (h - a)
        tail = 2.0 - 0.5 * acc * (1.0 - h) ** 2
        rise = np.where(h < a, lead, np.where(h > 1.0 - a, tail, mid))
    return np.asarray(np.where(up, -1.0 + rise, 1.0 - rise))


@dataclass(frozen=True)
class LissajousScan:
    """x = cx + ax sin(2 pi fx t + phx), likewise for the second axis; ``periods`` repeats of
    the common period 1 / gcd(fx, fy) (frequencies must share one)."""

    axes: tuple[str, str]
    spans_m: tuple[float, float]
    centres_m: tuple[float, float]
    frequencies_hz: tuple[float, float]
    phases_rad: tuple[float, float] = (0.0, math.pi / 2.0)
    periods: int = 1

    def validated(self, rate_hz: float) -> 'LissajousScan':
        if len(self.axes) != 2 or self.axes[0] == self.axes[1]:
            raise ValueError(f'a Lissajous scan needs two different axes, not {self.axes}')
        for name, pair in (('spans_m', self.spans_m), ('frequencies_hz', self.frequencies_hz)):
            for v in pair:
                _finite_positive(name, v)
        if not all(math.isfinite(v) for v in (*self.centres_m, *self.phases_rad)):
            raise ValueError('centres_m and phases_rad must be finite')
        if not 1 <= self.periods <= 100_000:
            raise ValueError(f'periods must be 1..100000, not {self.periods}')
        if self.period_samples(rate_hz) * self.periods > MAX_SAMPLES:
            raise ValueError('the scan is longer than a precomputed scan may be')
        return self

    def common_period_s(self) -> float:
        """1 / gcd of the two frequencies, which must be multiples of 1 mHz."""
        milli = [round(f * 1000.0) for f in self.frequencies_hz]
        for f, m in zip(self.frequencies_hz, milli):
            if m <= 0 or abs(f * 1000.0 - m) > 1e-6 * m:
                raise ValueError(f'Lissajous frequencies must be multiples of 1 mHz: {f!r}')
        return 1000.0 / math.gcd(*milli)

    def period_samples(self, rate_hz: float) -> int:
        exact = self.common_period_s() * rate_hz
        n = int(round(exact))
        if abs(exact - n) > 1e-6 * exact or n < 16:
            raise ValueError(f'the common period {self.common_period_s():g} s is not a whole '
                             f'number (>= 16) of samples at {rate_hz:g} Hz')
        return n

    def one_period(self, rate_hz: float) -> dict[str, ndarray]:
        n = self.period_samples(rate_hz)
        t = np.arange(n) / rate_hz
        return {a: c + 0.5 * s * np.sin(2.0 * np.pi * f * t + ph)
                for a, s, c, f, ph in zip(self.axes, self.spans_m, self.centres_m,
                                          self.frequencies_hz, self.phases_rad)}

    def generate(self, rate_hz: float) -> dict[str, ndarray]:
        self.validated(rate_hz)
        return {a: np.tile(v, self.periods) for a, v in self.one_period(rate_hz).items()}


def check_tables(tables: Mapping[str, Any], axes: Sequence[str]) -> int:
    """Every named axis exists, every table is finite and non-empty, all have one length;
    returns it. ValueError naming what is wrong (nothing moves)."""
    unknown = [a for a in tables if a not in axes]
    if unknown:
        raise ValueError(f'unknown axis {", ".join(map(repr, unknown))}: the stage has '
                         f'{", ".join(axes)}')
    if not tables:
        raise ValueError('a stage trajectory names at least one axis')
    lengths = {a: len(v) for a, v in tables.items()}
    if len(set(lengths.values())) != 1:
        raise ValueError('tables of different lengths: ' +
                         ', '.join(f'{a} {n}' for a, n in lengths.items()))
    for a, v in tables.items():
        x = np.asarray(v, float)
        if x.size == 0 or not np.all(np.isfinite(x)):
            raise ValueError(f'axis {a}: the table must be non-empty and finite')
    return next(iter(lengths.values()))


def check_slew(axis: str, table: ndarray, rate_hz: float, volts_per_m: float,
               slew_v_per_s: float, line_rate_hz: float = 0.0) -> None:
    """Refuse a table whose steepest part, in volts through the stage's mean volts per metre
    and ``SLEW_MARGIN``, would need more than the slew limit: the last stage would cut it,
    and the stage would lag behind the scan. With ``line_rate_hz`` the reason names the
    highest line rate that fits (the speed scales with it)."""
    if len(table) < 2:
        return
    speed = float(np.max(np.abs(np.diff(table)))) * rate_hz         # m/s
    need = speed * volts_per_m * SLEW_MARGIN
    if need > slew_v_per_s:
        fits = f'; at most {line_rate_hz * slew_v_per_s / need:.4g} Hz fits' \
            if line_rate_hz > 0 else ''
        raise ValueError(f'axis {axis}: the scan needs {speed * 1e3:.4g} mm/s, about '
                         f"{need:.4g} V/s with the stage's {volts_per_m * 1e-6:.3g} V/um and "
                         f'a x{SLEW_MARGIN:g} margin, beyond limits.slew_rate_v_per_s '
                         f'{slew_v_per_s:g} V/s{fits}')
