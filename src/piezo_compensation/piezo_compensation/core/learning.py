"""Iterative learning control (ILC) for built-in trajectories that repeat period after period.

Why: a scanning instrument moves along the same line scan again and again. Whatever error
is left by the inverse P-I model, the PI and the 2-DOF inverse (hysteresis harmonics, model
error, the loop's lag) repeats with the trajectory, so it can be learned: after period j
the whole error e_j is known and a correction table u_j, added to the reference, is
updated between two periods

    U_{j+1}(f_h) = Q(f_h) (U_j(f_h) + gain * L(f_h) E_j(f_h))

on the harmonics f_h = h / period of the trajectory (one real FFT of a period; the update is
non-causal, zero-phase and exact for a periodic signal). The per-sample path only reads the
tables (:meth:`PeriodicLearner.step`).

L is the inverse of the loop from the reference to the measurement, T, built from what the
loop already has: its PI and notch (C) and the stable inverse F ~ G^-1 of the identified
vibration model (``two_dof.fir_taps``, which includes the hold and the loop's one-sample
delay). With G = 1/F, T = (C + F_2dof) / (F + C), where F_2dof = F when the 2-DOF feedforward
is on (it is then computed from the corrected reference, so T = 1 in F's band) and 0 when it
is off. Q is 1 up to ``cutoff_hz`` and 0 above: beyond it the model is not trusted (the
stable inverse ends below the resonance). Convergence needs |1 - gain T_true / T_model| < 1
below the cut, i.e. a model error below 100 % at gain 1 (tests: vibration gain +-10 %,
resonance +-3 %).

The first period of a run is not learned from (its error holds the start transient, which
does not repeat). Safety: the table is bounded (``max_correction_m``) and the last stage
still clamps and slew-limits whatever it is given. A period with a fault, a limit hit or a
setpoint message from the topic gives no update. If a period's e_rms grows
``monitor_periods`` times in a row, or jumps to three times the best, learning freezes and
the best table so far is played from then on.
"""

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy import ndarray
from scipy import signal

from . import feedforward
from .chain import ChainConfig
from .lead import lead_biquad_coefficients
from .notch import biquad_coefficients

TABLE_FILE_FORMAT = 'piezo_learning_tables/1'
PERIODIC_KINDS = ('sine', 'triangle', 'table')
MAX_CUTOFF_PER_RATE = 0.45   # learning never reaches closer to Nyquist than this
RISING_FACTOR = 1.01     # 'grew': by more than the scatter of a converged period
BLOWUP_FACTOR = 3.0      # a period this much worse than the best freezes at once


@dataclass(frozen=True)
class LearningSettings:
    """``learning.*`` parameters (validated by ``parameters.settings_from_values``)."""

    enabled: bool = True           # update the table (False: replay the stored table as is)
    gain: float = 0.9              # learning gain gamma, (0, 2)
    cutoff_hz: float = 1000.0      # Q: harmonics above this (or 0.45 rate) not learned [Hz]
    max_periods: int = 20          # periods of a learning run that asks for 0
    max_correction_m: float = 10e-6   # bound on |u| [m]
    monitor_periods: int = 3       # e_rms growing this many periods in a row -> freeze

    def validated(self, rate_hz: float) -> 'LearningSettings':
        if not 0.0 < self.gain < 2.0:
            raise ValueError(f'learning.gain = {self.gain:g} must be in (0, 2)')
        if not self.cutoff_hz > 0.0:
            raise ValueError(f'learning.cutoff_hz = {self.cutoff_hz:g} must be > 0')
        if not 1 <= self.max_periods <= 100_000:
            raise ValueError('learning.max_periods must be in 1..100000')
        if not 0.0 < self.max_correction_m <= 1e-3:
            raise ValueError('learning.max_correction_m must be in (0, 1e-3] m')
        if not 1 <= self.monitor_periods <= 1000:
            raise ValueError('learning.monitor_periods must be in 1..1000')
        return self


def period_samples(kind: str, rate_hz: float, frequency_hz: float, table_len: int) -> int:
    """Samples of one period of a periodic trajectory; ValueError if it has none."""
    if kind not in PERIODIC_KINDS:
        raise ValueError(f"learning needs a periodic trajectory ({', '.join(PERIODIC_KINDS)}),"
                         f" not '{kind}'")
    if kind == 'table':
        n = table_len
    else:
        exact = rate_hz / frequency_hz
        n = int(round(exact))
        if abs(exact - n) > 1e-6 * exact:
            raise ValueError(f'learning needs a whole number of samples per period: '
                             f'rate_hz / frequency_hz = {exact:.6g}')
    if not 8 <= n <= 2_000_000:
        raise ValueError(f'a learning period must have 8..2000000 samples, not {n}')
    return n


def loop_response(config: ChainConfig, taps: tuple[float, ...], two_dof: bool, f_hz: ndarray
                  ) -> ndarray:
    """T(f): reference -> measurement of the loop, with G = 1/F (module docstring)."""
    rate = config.rate_hz
    f_inv = feedforward.frequency_response(taps, f_hz, rate)
    z = np.exp(2j * np.pi * f_hz / rate)
    n = np.ones_like(z)
    if config.notch_enabled:
        b0, b1, b2, a1, a2 = biquad_coefficients(config.notch, rate)
        _, n = signal.freqz([b0, b1, b2], [1.0, a1, a2], worN=f_hz, fs=rate)
    if not config.feedback_enabled:
        return np.ones_like(z) if two_dof else n / f_inv
    if config.lead_enabled:
        b0, b1, b2, a1, a2 = lead_biquad_coefficients(config.lead, rate)
        n = n * signal.freqz([b0, b1, b2], [1.0, a1, a2], worN=f_hz, fs=rate)[1]
    with np.errstate(divide='ignore', invalid='ignore'):
        c = (config.kp + config.ki / (rate * (z - 1.0))) * n   # PI (fwd Euler) * lead * notch
        c[f_hz == 0] = 1e12                                   # the integrator at DC
        return (c + (f_inv if two_dof else 0.0)) / (f_inv + c)


def learning_filter(config: ChainConfig, taps: tuple[float, ...], two_dof: bool, n: int,
                    cutoff_hz: float) -> ndarray:
    """Q(f_h) L(f_h) on the rfft bins of an n-sample period (0 where Q cuts)."""
    f = np.fft.rfftfreq(n, 1.0 / config.rate_hz)
    t = loop_response(config, taps, two_dof, f)
    ql = np.zeros(len(f), complex)
    cut = min(cutoff_hz, MAX_CUTOFF_PER_RATE * config.rate_hz)
    if not two_dof:
        # One degree of freedom: the learning inverts the feedback's closed loop T, whose
        # gain falls beyond its bandwidth, where 1/T amplifies every error of the model. A
        # 50 Hz scan with a 1.4 kHz cut (the 2-DOF design's) on a 164 Hz loop froze at 1.6 %
        # after 4 periods; learn only up to where |T| first falls under -3 dB.
        below = np.flatnonzero((f > 0) & (np.abs(t) < 1 / math.sqrt(2)))
        if len(below):
            cut = min(cut, float(f[below[0]]))
    keep = (f <= cut) & (np.abs(t) > 1e-3)
    ql[keep] = 1.0 / t[keep]
    return ql


def period_key(kind: str, amplitude: float, offset: float, frequency_hz: float,
               samples: tuple[float, ...], rate_hz: float) -> str:
    """A stable text key of one period's definition (the store and the table file)."""
    if kind == 'table':
        shape = 'samples=' + ','.join(repr(float(x)) for x in samples)
    else:
        shape = f'amplitude={amplitude!r},offset={offset!r},frequency_hz={frequency_hz!r}'
    return f'{kind}@{rate_hz!r}Hz:{shape}'


@dataclass(frozen=True)
class LearnedTable:
    """The best correction learned for one trajectory period."""

    key: str
    rate_hz: float
    correction_m: tuple[float, ...]
    erms_m: float                  # e_rms of the period that table gave
    periods: int                   # periods learned in all


class LearningStore:
    """Learned tables by trajectory key; kept across runs, saved to and loaded from JSON."""

    def __init__(self) -> None:
        self.tables: dict[str, LearnedTable] = {}

    def get(self, key: str) -> LearnedTable | None:
        return self.tables.get(key)

    def put(self, table: LearnedTable) -> None:
        self.tables[table.key] = table

    def save(self, path: str) -> int:
        doc = {'format': TABLE_FILE_FORMAT,
               'tables': [{'key': t.key, 'rate_hz': t.rate_hz, 'erms_m': t.erms_m,
                           'periods': t.periods, 'correction_m': list(t.correction_m)}
                          for t in self.tables.values()]}
        with open(path, 'w') as f:
            json.dump(doc, f)
        return len(self.tables)

    def load(self, path: str, rate_hz: float) -> int:
        """Add the tables of ``path`` (ValueError on a bad file or another rate)."""
        with open(path) as f:
            doc = json.load(f)
        if not isinstance(doc, Mapping) or doc.get('format') != TABLE_FILE_FORMAT:
            raise ValueError(f'{path}: not a learning table file ({TABLE_FILE_FORMAT})')
        loaded = []
        for t in doc['tables']:
            u = tuple(float(x) for x in t['correction_m'])
            if float(t['rate_hz']) != rate_hz:
                raise ValueError(f"{path}: table for {t['rate_hz']} Hz, the loop runs at "
                                 f'{rate_hz:g} Hz')
            if not u or not all(math.isfinite(x) for x in u):
                raise ValueError(f"{path}: table {t['key']!r} holds non-finite values")
            loaded.append(LearnedTable(str(t['key']), rate_hz, u, float(t['erms_m']),
                                       int(t['periods'])))
        for t in loaded:
            self.put(t)
        return len(loaded)


@dataclass
class PeriodReport:
    """What one finished period gave (the node publishes and logs it)."""

    run_id: int
    period: int                    # 0-based period of the run
    erms_m: float
    erms_pct: float                # of the reference's range (eq. 12)
    updated: bool                  # the table was updated from this period
    state: str                     # 'learning', 'replay', 'frozen: ...', 'discarded: ...'


class PeriodicLearner:
    """The learning state of one run; :meth:`step` is the per-sample part.

    ``reference_m`` is one period of the desired trajectory. The tables the step reads are
    Python lists (a list index is the cheapest read here); the update between periods is
    numpy. ``ff_taps`` given: the 2-DOF feedforward is recomputed from the corrected
    reference each period (circular: the signal is periodic).
    """

    def __init__(self, run_id: int, key: str, reference_m: ndarray, learning_filter: ndarray,
                 settings: LearningSettings, initial_m: ndarray | None,
                 ff_taps: tuple[float, ...] | None, first_ff_m: list[float] | None,
                 position_range_m: tuple[float, float], stored_periods: int = 0) -> None:
        self.run_id, self.key = run_id, key
        self.n = len(reference_m)
        self.r = np.asarray(reference_m, float)
        self.r_list = self.r.tolist()
        self.ql = learning_filter
        self.settings = settings
        self.u = np.zeros(self.n) if initial_m is None else np.asarray(initial_m, float)
        self._taps_f = None if ff_taps is None else \
            feedforward.frequency_response(ff_taps, np.fft.rfftfreq(self.n), 1.0)
        self.range_m = float(self.r.max() - self.r.min()) or 1.0
        self.lo, self.hi = position_range_m
        self.stored_periods = stored_periods   # periods the initial table was learned over
        self.stored = False            # the best table went to the store
        # per-sample state
        self.i = 0
        self.e = [0.0] * self.n
        self.tainted = ''
        self.due = False
        self.desired_m = self.correction_m = 0.0
        self.ff_table: list[float] | None = None
        self._install(self.u, first_ff_m)
        # per-period state
        self.period = 0
        self.history: list[float] = []
        self.best_erms = math.inf
        self.best_u = self.u.copy()
        self.rising = 0
        self.frozen = ''

    def _install(self, u: ndarray, ff_m: list[float] | None = None) -> None:
        lim = self.settings.max_correction_m
        self.u = u = u.clip(-lim, lim)
        if self._taps_f is not None:      # the chain adds u after clamping r: F (clamp(r) + u)
            ref = self.r.clip(self.lo, self.hi) + u
            self.ff_table = ff_m if ff_m is not None else \
                np.fft.irfft(np.fft.rfft(ref) * self._taps_f, self.n).tolist()
        self._u_list = u.tolist()

    # ------------------------------------------------------------ the hot path
    def taint(self, why: str) -> None:
        """This period gives no update (a fault, a limit hit, a setpoint message)."""
        if not self.tainted:
            self.tainted = why

    def step(self, measured_m: float) -> float | None:
        """Record this sample's error; set ``desired_m`` and ``correction_m`` (the chain's
        reference and correction) and return the feedforward (None without 2-DOF)."""
        i = self.i
        r = self.r_list[i]
        self.desired_m = r
        self.correction_m = self._u_list[i]
        self.e[i] = r - measured_m
        ff = self.ff_table
        if i + 1 < self.n:
            self.i = i + 1
        else:
            self.i = 0
            self.due = True
        return ff[i] if ff is not None else None

    # ------------------------------------------------------------ between periods
    def finish_period(self) -> PeriodReport:
        """The update after a period (call before the next period's first sample)."""
        self.due = False
        e = np.asarray(self.e)
        erms = float(np.sqrt(np.mean(e * e)))
        self.history.append(erms)
        state, updated = self._decide(erms)
        if updated:
            self._install(np.fft.irfft(self._update_spectrum(e), self.n))
        elif self.period == 0 and self._taps_f is not None:
            self._install(self.u)        # from period 1 on, the periodic feedforward
        report = PeriodReport(self.run_id, self.period, erms, 100.0 * erms / self.range_m,
                              updated, state)
        self.period += 1
        self.tainted = ''
        return report

    def _update_spectrum(self, e: ndarray) -> ndarray:
        q = self.ql != 0
        return np.where(q, np.fft.rfft(self.u) + self.settings.gain * self.ql * np.fft.rfft(e),
                        0.0)

    def _decide(self, erms: float) -> tuple[str, bool]:
        """(state, update?) for a period of e_rms ``erms`` played with the table ``self.u``."""
        if self.frozen:
            return self.frozen, False
        if self.tainted:
            return f'discarded: {self.tainted}', False
        if not self.settings.enabled:
            return 'replay', False
        if self.period == 0:
            # the run started from rest: this period's error holds the start transient,
            # which does not repeat; learning it would put it into every later period
            return 'start transient: not learned', False
        if erms < self.best_erms:
            self.best_erms, self.best_u = erms, self.u.copy()
        prev = self.history[-2] if len(self.history) > 1 else math.inf
        # growth beyond the period-to-period scatter of the noise floor
        self.rising = self.rising + 1 if erms > RISING_FACTOR * prev else 0
        why = ''
        if self.rising >= self.settings.monitor_periods:
            why = f'e_rms grew {self.rising} periods in a row'
        elif erms > BLOWUP_FACTOR * self.best_erms:
            why = f'e_rms {erms / self.best_erms:.1f} times the best period'
        if why:
            self.frozen = (f'frozen: {why}; playing the best table (e_rms '
                           f'{self.best_erms * 1e9:.1f} nm)')
            self._install(self.best_u.copy())
            return self.frozen, False
        return 'learning', True

    def best_table(self, rate_hz: float) -> LearnedTable:
        """The best table of this run, for the store."""
        return LearnedTable(self.key, rate_hz, tuple(self.best_u.tolist()), self.best_erms,
                            self.stored_periods + len(self.history))
