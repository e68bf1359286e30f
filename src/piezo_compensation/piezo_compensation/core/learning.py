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

L is the inverse of the loop from the reference to the measurement, T = G (C + F_2dof) /
(1 + G C), built from what the loop already has: its PI, lead and notch (C), the stable
inverse F ~ G^-1 (``two_dof.fir_taps``; F_2dof = F when the 2-DOF feedforward is on, which
is then computed from the corrected reference, and 0 when it is off) and the identified
plant G as the loop sees it, its delay included (``learning.plant_taps``, written by
design_controller from the vibration model). Without a plant model (the default) G is
taken as 1/F, which holds only inside F's band: there T = 1 with 2-DOF.

Q is 1 up to ``cutoff_hz`` and 0 above. design_controller derives the cut-off from the same
model at the loop's rate: the highest harmonic below which the update still contracts,
|1 - gain T_true / T| < 1, for a plant whose gain is off by 10 % and whose modes are off by
3 % (``design.learning_cutoff``). Harmonics where |T| < ``learning_design.MIN_LOOP_GAIN``
are never learned (1/T would amplify the sensor noise more than tenfold). Without a plant
model the old rule holds: the cut stays inside F's band, and without 2-DOF below the -3 dB
point of T.

A new table starts at a period boundary, but the loop does not answer it at once: the 2-DOF
inverse looks ahead P samples and the closed loop rings on. The period after an update holds
that transient, which the update formula (a steady-state one) knows nothing of; learned from,
it made 50 and 100 Hz scans at 5 and 10 kHz oscillate and freeze. So when the loop's
response to a change of table lasts longer than ``learning_design.SETTLE_SHARE`` of a period,
each update is followed by ``settle_periods`` periods (enough to cover it) that are played,
reported ('settling') and not learned from. The filter, the cut and the settling are computed
by ``learning_design`` (scipy) where a run is asked for; this module runs them (numpy only).

The first period of a run is not learned from (its error holds the start transient, which
does not repeat). A run that starts on its trajectory observes first: until its first update
it plays the loop a run seen once plays (the lag in it), so its first periods are first
sight, and that update turns the observed error into the learning loop's
(``LearningDesign.observed_ratio``); the loop then bypasses the lag (``observing``).
Safety: the table is bounded (``max_correction_m``) and the last stage still clamps and
slew-limits whatever it is given. A period with a fault, a limit hit or a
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

from . import feedforward
from .snapshots import LearnerState

TABLE_FILE_FORMAT = 'piezo_learning_tables/1'
PERIODIC_KINDS = ('sine', 'triangle', 'table')
NO_PLANT_MODEL = (0.0,)      # learning.plant_taps default: no model, G = 1/F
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
    plant_taps: tuple[float, ...] = NO_PLANT_MODEL   # G as the loop sees it, lags -P..P

    @property
    def has_plant_model(self) -> bool:
        return self.plant_taps != NO_PLANT_MODEL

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
        if self.has_plant_model:
            validate_plant_taps(self.plant_taps)
        return self


def validate_plant_taps(taps: tuple[float, ...]) -> None:
    """ValueError unless ``taps`` can be a plant model: odd count, finite, bounded, a DC gain
    in (0.1, 10) (the plant from the position reference to the measurement is about 1)."""
    n = len(taps)
    if n % 2 == 0 or n > 8001:
        raise ValueError(f'learning.plant_taps needs an odd number of taps (1..8001), got {n}')
    if not all(math.isfinite(t) and abs(t) <= 50.0 for t in taps):
        raise ValueError('learning.plant_taps must be finite numbers within +-50')
    if not 0.1 < sum(taps) < 10.0:
        raise ValueError(f'learning.plant_taps: DC gain {sum(taps):.4g} is not in (0.1, 10) '
                         '(not a model of this plant?)')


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


@dataclass(frozen=True)
class LearningDesign:
    """What a learning run needs from the loop model for one period of ``n`` samples
    (computed by ``learning_design.learning_design``)."""

    filter: ndarray               # Q(f_h) L(f_h) on the rfft bins (0 where Q cuts)
    cutoff_hz: float              # the highest harmonic learned [Hz] (0: none)
    transient_samples: int        # span of the loop's response to a change of table
    settle_periods: int           # periods played, not learned from, after each update
    # S / S_lag on the bins (``learning_design.observed_ratio``): the first update comes
    # from a period played with the lag, the loop a run seen once plays; None: no lag
    observed_ratio: ndarray | None = None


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


def fade_in_weights(n: int) -> ndarray:
    """The weights of a learning run's first period (``PeriodicLearner``, ``fade_in``):
    a raised cosine from 0 to 1 over the period, whose slope is 0 at both ends.

    Why: a run that starts from rest at full speed (a sine at its zero crossing) kicks the
    stage; that start transient made the first period of a learned 50 / 100 Hz sine 1.0 /
    2.7 % against 0.19 / 0.37 % once it has passed (first sight, the same loop). Faded in,
    the reference leaves the held point with zero velocity and reaches the trajectory, with
    its velocity, at the period's end, so the next period starts in steady state."""
    return 0.5 * (1.0 - np.cos(np.pi * np.arange(n) / n))


def faded(reference_m: ndarray, weights: ndarray, from_m: float) -> ndarray:
    """A period faded in from ``from_m`` (the reference before the run): p + w (r - p)."""
    return from_m + weights * (np.asarray(reference_m, float) - from_m)


def ramp_shift_samples(taps: tuple[float, ...]) -> float:
    """What the 2-DOF inverse adds to a ramp of unit slope (per sample): F(k) = k + shift."""
    x = np.arange(4 * len(taps), dtype=float)
    mid = len(x) // 2
    return float(feedforward.apply(taps, x)[mid] - x[mid])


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
                 position_range_m: tuple[float, float], stored_periods: int = 0,
                 settle_periods: int = 0, drift_m_per_sample: float = 0.0,
                 range_m: float = 0.0, fade_from_m: float | None = None,
                 observed_ratio: ndarray | None = None, ff_offset_m: ndarray | None = None,
                 ff_offset_drift_m_per_sample: float = 0.0) -> None:
        """``drift_m_per_sample``: the desired trajectory is ``reference_m`` repeated plus a
        ramp of this slope (a raster's slow axis: one line higher each period); what repeats
        is learned. ``range_m``: what e_rms % is of (default: ``reference_m``'s range).
        ``fade_from_m`` (the reference before the run): period 0 plays the reference faded
        in from it and the correction faded in from 0 (``fade_in_weights``; ``first_ff_m``:
        the feedforward of that faded period); from period 1 on, the trajectory itself.
        ``observed_ratio`` and no table to start from: it observes first (module docstring).
        ``ff_offset_m``, ``ff_offset_drift_m_per_sample``: ``_set_feedforward_offset``."""
        self.run_id, self.key = run_id, key
        self.n = len(reference_m)
        self.r = np.asarray(reference_m, float)
        self.r_list = self.r.tolist()
        self.ql, self.settings = learning_filter, settings
        self.u = np.zeros(self.n) if initial_m is None else np.asarray(initial_m, float)
        self.ff_taps = ff_taps
        self._taps_f = None if ff_taps is None else \
            feedforward.periodic_response(ff_taps, self.n)
        self.range_m = range_m or float(self.r.max() - self.r.min()) or 1.0
        self.drift = float(drift_m_per_sample)
        self.base_m = 0.0              # the ramp at this period's first sample
        self._set_feedforward_offset(ff_offset_m, ff_offset_drift_m_per_sample)
        self.lo, self.hi = position_range_m
        self.stored_periods = stored_periods   # periods the initial table was learned over
        self.stored = False            # the best table went to the store
        self.ff_table: list[float] | None = None
        self._install(self.u, first_ff_m)
        self.fade_from_m = fade_from_m
        if fade_from_m is not None:
            self._fade(fade_from_m)
        self.settle_periods = settle_periods
        self.observed_ratio = observed_ratio
        self._start_run(observed_ratio is not None and initial_m is None and settings.enabled)

    def _set_feedforward_offset(self, offset_m: ndarray | None, drift_m_per_sample: float
                                ) -> None:
        """``offset_m`` (one period) and ``drift_m_per_sample``: what the 2-DOF feedforward
        tracks beyond the corrected reference, period after period on that ramp (a stage's
        decoupling, ``coupling.decoupled_periods``); the error is still of the reference
        alone. Without it a stage's learning run starts as the first-sight loop without
        decoupling: its first periods read up to 1.8x the decoupled loop's."""
        self.ff_offset = None if offset_m is None else np.asarray(offset_m, float)
        self.ff_offset_drift = float(drift_m_per_sample)
        # the feedforward's ramp: the reference's and its offset's
        self.ff_drift = self.drift + self.ff_offset_drift
        self.ff_base_m = 0.0
        # the 2-DOF inverse of a ramp is the ramp shifted by its taps' first moment
        self._ff_ramp = 0.0 if self.ff_taps is None or not self.ff_drift else \
            self.ff_drift * ramp_shift_samples(self.ff_taps)

    def _start_run(self, observing: bool) -> None:
        """The per-sample and per-period state of a run at its start."""
        self.i = 0
        self.e = [0.0] * self.n
        self.tainted = ''
        self.due = False
        self.desired_m = self.correction_m = 0.0
        self.period = 0
        self.history: list[float] = []
        self.best_erms = math.inf
        self.best_u = self.u.copy()
        self.rising = 0
        self.frozen = ''
        self.settle_left = 0           # periods still to play before the next is learned from
        self.last_learned_erms = math.inf
        # read by the loop each sample: True while the run plays the first-sight loop
        self.observing = observing
        self.best_observed = False     # the best period so far was an observed one

    def snapshot(self) -> LearnerState:
        return LearnerState(
            self.run_id, self.key, tuple(self.r.tolist()), tuple(self.ql.tolist()),
            self.settings, self.ff_taps, (self.lo, self.hi), self.stored_periods,
            self.settle_periods, tuple(self.u.tolist()),
            None if self.ff_table is None else tuple(self.ff_table),
            self.i, tuple(self.e), self.tainted, self.due, self.desired_m, self.correction_m,
            self.period, tuple(self.history), self.best_erms, tuple(self.best_u.tolist()),
            self.rising, self.frozen, self.settle_left, self.last_learned_erms, self.stored,
            self.drift, self.base_m, self.range_m, self.fade_from_m,
            None if self.observed_ratio is None else tuple(self.observed_ratio.tolist()),
            self.observing, self.best_observed,
            None if self.ff_offset is None else tuple(self.ff_offset.tolist()),
            self.ff_offset_drift, self.ff_base_m)

    @classmethod
    def from_snapshot(cls, s: LearnerState) -> 'PeriodicLearner':
        lr = cls(s.run_id, s.key, np.asarray(s.reference_m, float),
                 np.asarray(s.learning_filter, complex), s.settings,
                 np.asarray(s.correction_m, float), s.ff_taps,
                 None if s.ff_table_m is None else list(s.ff_table_m), s.position_range_m,
                 s.stored_periods, s.settle_periods, s.drift_m_per_sample, s.range_m,
                 s.fade_from_m if s.period == 0 else None,
                 None if s.observed_ratio is None else np.asarray(s.observed_ratio, complex),
                 None if s.ff_offset_m is None else np.asarray(s.ff_offset_m, float),
                 s.ff_offset_drift_m_per_sample)
        lr.observing, lr.best_observed = s.observing, s.best_observed
        lr.fade_from_m = s.fade_from_m
        lr.base_m = s.base_m
        lr.ff_base_m = s.ff_base_m
        lr.i, lr.e, lr.tainted, lr.due = s.index, list(s.errors_m), s.tainted, s.due
        lr.desired_m, lr.correction_m, lr.period = s.desired_m, s.correction_now_m, s.period
        lr.history, lr.best_erms = list(s.history), s.best_erms_m
        lr.best_u = np.asarray(s.best_correction_m, float)
        lr.rising, lr.frozen, lr.settle_left = s.rising, s.frozen, s.settle_left
        lr.last_learned_erms, lr.stored = s.last_learned_erms_m, s.stored
        return lr

    def _fade(self, from_m: float) -> None:
        """Period 0's tables faded in (``fade_from_m``); ``finish_period`` puts them back."""
        w = fade_in_weights(self.n)
        self.r_list = faded(self.r, w, from_m).tolist()
        self._u_list = (w * self.u).tolist()

    def _install(self, u: ndarray, ff_m: list[float] | None = None) -> None:
        lim = self.settings.max_correction_m
        # the share of the period where the table wanted more than its bound (reported)
        self.at_bound_share = float(np.mean(np.abs(u) >= lim)) if len(u) else 0.0
        self.u = u = u.clip(-lim, lim)
        if self._taps_f is not None:      # the chain adds u after clamping r: F (clamp(r) + u)
            ref = self.r.clip(self.lo, self.hi) + u
            if self.ff_offset is not None:
                ref = ref + self.ff_offset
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
        ramp = self.base_m + self.drift * i       # 0.0 on a periodic run: r unchanged
        r = self.r_list[i] + ramp
        self.desired_m = r
        self.correction_m = self._u_list[i]
        self.e[i] = r - measured_m
        ff = self.ff_table
        if i + 1 < self.n:
            self.i = i + 1
        else:
            self.i = 0
            self.due = True
        if ff is None:
            return None
        return ff[i] + self.ff_base_m + self.ff_drift * i + self._ff_ramp

    # ------------------------------------------------------------ between periods
    def finish_period(self) -> PeriodReport:
        """The update after a period (call before the next period's first sample)."""
        self.due = False
        e = np.asarray(self.e)
        erms = float(np.sqrt(np.mean(e * e)))
        self.history.append(erms)
        state, updated = self._decide(erms)
        if self.period == 0 and self.fade_from_m is not None:
            self.r_list = self.r.tolist()       # the faded-in period is over
            self._u_list = self.u.tolist()
        if updated:
            self._install(np.fft.irfft(self._update_spectrum(e), self.n))
            self.settle_left = self.settle_periods
            if self.observing:
                # the loop changes with the new table: the next period holds both
                # transients and is played, not learned from
                self.observing = False
                self.settle_left = max(1, self.settle_periods)
        elif self.period == 0 and self._taps_f is not None:
            self._install(self.u)        # from period 1 on, the periodic feedforward
        if updated and self.at_bound_share > 0.0:
            state += (f'; correction at its bound (learning.max_correction_m '
                      f'{self.settings.max_correction_m * 1e6:g} um) on '
                      f'{100.0 * self.at_bound_share:.0f} % of the period')
        report = PeriodReport(self.run_id, self.period, erms, 100.0 * erms / self.range_m,
                              updated, state)
        self.period += 1
        self.base_m += self.drift * self.n
        self.ff_base_m += self.ff_drift * self.n
        self.tainted = ''
        return report

    def _update_spectrum(self, e: ndarray) -> ndarray:
        q = self.ql != 0
        spectrum = np.fft.rfft(e)
        if self.observing and self.observed_ratio is not None:
            spectrum = spectrum * self.observed_ratio   # observed with the lag: turned
        return np.where(q, np.fft.rfft(self.u) + self.settings.gain * self.ql * spectrum, 0.0)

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
        if self.settle_left:
            self.settle_left -= 1
            return "settling: the last update's transient, not learned", False
        if erms < self.best_erms:
            self.best_erms, self.best_u = erms, self.u.copy()
            self.best_observed = self.observing
        prev, self.last_learned_erms = self.last_learned_erms, erms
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
            # the best was the first-sight loop itself: it plays again, as it was observed
            self.observing = self.best_observed
            return self.frozen, False
        return 'learning', True

    def best_table(self, rate_hz: float) -> LearnedTable:
        """The best table of this run, for the store."""
        return LearnedTable(self.key, rate_hz, tuple(self.best_u.tolist()), self.best_erms,
                            self.stored_periods + len(self.history))
