"""A run of the loop: its definition, what is computed before its first sample, and the run
being played.

:class:`TrajectorySpec` names a built-in trajectory exactly (frozen, hashable: the key of
its learned table). :func:`prepare_run` computes what comes before the first sample (the
waveform; for learning, the design from the loop model), where the run is asked for: a loop
in another process receives it ready-made (:class:`PreparedRun`) and neither generates
waveforms nor loads scipy between two ticks. :class:`TrajectoryRun` is the run the loop
plays, with what depends on its live state (start index, 2-DOF feedforward, learner).
"""

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from . import feedforward, learning, trajectories
from .learning import PeriodicLearner
from .loop_settings import LoopSettings
from .snapshots import RunState


@dataclass(frozen=True)
class TrajectorySpec:
    """The definition of a built-in trajectory run (the fields of ``StartTrajectory``).

    Frozen and hashable: it names the run's waveform exactly.
    """

    kind: str
    duration_s: float = 1.0
    amplitude: float = 0.0
    offset: float = 0.0
    frequency_hz: float = 1.0
    step_period_s: float = 0.01
    levels: tuple[float, ...] = ()
    samples: tuple[float, ...] = ()
    seed: int = 0
    open_loop_voltage: bool = False

    def period_key(self, rate_hz: float) -> str:
        """The key of this trajectory's period in the learning store."""
        return learning.period_key(self.kind, self.amplitude, self.offset, self.frequency_hz,
                                   self.samples, rate_hz)

    def generate(self, rate_hz: float) -> np.ndarray:
        """The whole waveform at ``rate_hz`` (metres, or volts for an open-loop run)."""
        return trajectories.generate(self.kind, rate_hz, self.duration_s, self.amplitude,
                                     self.offset, self.frequency_hz, self.step_period_s,
                                     list(self.levels), list(self.samples), self.seed)


@dataclass(frozen=True)
class PreparedRun:
    """A run's numerics that come before its first sample (``prepare_run``): the waveform and,
    for learning, the filter from the loop model. Computed where the run is asked for; the
    driver's loop process receives them ready-made, so it neither generates waveforms nor
    loads scipy between two ticks. What depends on the loop's live state (the 2-DOF preview
    from the present reference, the stored table) is added when the run starts."""

    spec: TrajectorySpec
    values: np.ndarray               # the whole run; one period of a learning run
    learn: bool = False
    periods: int = 0                 # learning: periods to play (0: learning.max_periods)
    design: Any = None               # learning_design.LearningDesign of a learning run
    # What the feedforward tracks instead of ``values`` (same length; the feedback still
    # compares the measurement with ``values``): a stage's decoupling (``coupling.py``)
    # takes the other axes' motion off it. None: the run's own values. A learning run's is
    # one period, repeated as ``values`` is, on a ramp steeper than ``values``' by
    # ``feedforward_offset_drift_m_per_sample``.
    feedforward_reference_m: Any = None
    # A learning run whose desired trajectory is its period repeated plus a ramp of this
    # slope (``PeriodicLearner``: a raster's slow axis), and the range its e_rms % is of.
    drift_m_per_sample: float = 0.0
    range_m: float = 0.0
    feedforward_offset_drift_m_per_sample: float = 0.0


def prepare_run(settings: LoopSettings, spec: TrajectorySpec, learn: bool = False,
                periods: int = 0) -> PreparedRun:
    """The waveform of ``spec`` at the settings' rate, and for ``learn`` one period of it
    with its learning design; ValueError on a bad spec."""
    rate = settings.chain.rate_hz
    if not learn:
        return PreparedRun(spec, spec.generate(rate))
    if spec.open_loop_voltage:
        raise ValueError('learning needs a closed-loop trajectory, not open-loop volts')
    if not 0 <= periods <= 100_000:
        raise ValueError('periods must be in 0..100000')
    n = learning.period_samples(spec.kind, rate, spec.frequency_hz, len(spec.samples))
    one = replace(spec, duration_s=n / rate).generate(rate)
    # imported here, not at the top: the loop process runs this module without scipy
    from .learning_design import learning_design
    design = learning_design(settings.chain, settings.two_dof_taps,
                             settings.two_dof_enabled, n, settings.learning)
    return PreparedRun(spec, one, True, periods, design)


class TrajectoryRun:
    """A trajectory being played: its samples, start index and 2-DOF feedforward.

    A learning run (``learner`` set) holds one period in ``values`` and repeats it for
    ``n_samples``; its references come from the learner's tables.
    """

    __slots__ = ('run_id', 'spec', 'values', 'start_k', 'ff', 'open_loop', 'n_samples',
                 'learner', 'span_m')

    def __init__(self, run_id: int, spec: TrajectorySpec, values: list[float], start_k: int,
                 ff: list[float] | None, n_samples: int | None = None,
                 learner: PeriodicLearner | None = None) -> None:
        self.run_id, self.spec, self.values, self.start_k = run_id, spec, values, start_k
        self.ff = ff                  # 2-DOF feedforward per sample [m], or None
        # read four times per sample: a plain slot, not a property through ``spec``
        self.open_loop = spec.open_loop_voltage
        self.n_samples = len(values) if n_samples is None else n_samples
        self.learner = learner
        # lowest and highest reference (or volts, open loop) asked for, before any clamp
        self.span_m = (min(values), max(values)) if values else (0.0, 0.0)

    def snapshot(self) -> RunState:
        return RunState(self.run_id, self.spec, tuple(self.values), self.start_k,
                        None if self.ff is None else tuple(self.ff), self.n_samples,
                        None if self.learner is None else self.learner.snapshot())

    @classmethod
    def from_snapshot(cls, s: RunState) -> 'TrajectoryRun':
        return cls(s.run_id, s.spec, list(s.values), s.start_k,
                   None if s.ff_m is None else list(s.ff_m), s.n_samples,
                   None if s.learner is None else PeriodicLearner.from_snapshot(s.learner))


def plain_run(prepared: PreparedRun, s: LoopSettings, run_id: int, start_k: int,
              reference_m: float) -> TrajectoryRun:
    """The run of ``prepared`` (not learning) from sample ``start_k``, with its 2-DOF
    feedforward computed over the whole run from the present reference ``reference_m``
    (exact preview); ValueError if a feedforward reference (decoupling) cannot act."""
    values = np.asarray(prepared.values, float)
    ff = None
    source = prepared.feedforward_reference_m
    if source is not None and (prepared.spec.open_loop_voltage or not s.two_dof_enabled
                               or len(source) != len(values)):
        raise ValueError('a feedforward reference (decoupling) acts through the 2-DOF '
                         'feedforward: it needs two_dof.enabled and a closed-loop run of '
                         'its length')
    if s.two_dof_enabled and not prepared.spec.open_loop_voltage:
        c = s.chain
        clamped = np.asarray(values if source is None else source, float).clip(
            c.position_min_m, c.position_max_m)
        # before the run: the present reference, shifted as the source shifts the run
        shift = 0.0 if source is None else float(source[0]) - float(values[0])
        ff = feedforward.apply(s.two_dof_taps, clamped, before_m=reference_m + shift).tolist()
    return TrajectoryRun(run_id, prepared.spec, values.tolist(), start_k, ff)


def _fade_from(r: np.ndarray, p: float) -> float | None:
    """Where period 0 fades in from (``learning.fade_in_weights``): the present reference
    ``p`` where the stage already stands within the trajectory's span (held at its first
    point, or after a run of it); else None: from farther away a fade over one period is a
    fast move the loop lags behind into the periods it learns from, so the run starts as it
    is. Only a faded-in run observes first (``PeriodicLearner.observing``): the observed
    ratio holds for a periodic error, and after a start from afar the lag's slow tail of
    the start transient is in the observed period (the ratio, up to the lag's DC gain at
    the low harmonics, would learn it)."""
    return p if float(r.min()) <= p <= float(r.max()) else None


def _feedforward_offset(prepared: PreparedRun, one: np.ndarray, two_dof: bool
                        ) -> np.ndarray | None:
    """What a learning run's feedforward tracks beyond its period ``one`` (its feedforward
    reference minus its values: a stage's decoupling), or None; ValueError if it cannot act."""
    source = prepared.feedforward_reference_m
    if source is None:
        return None
    if not two_dof or len(source) != len(one):
        raise ValueError('a feedforward reference (decoupling) acts through the 2-DOF '
                         'feedforward: a learning run needs two_dof.enabled and one '
                         'period of it')
    offset: np.ndarray = np.asarray(source, float) - one
    return offset


def learning_run(prepared: PreparedRun, s: LoopSettings, run_id: int, start_k: int,
                 reference_m: float, stored: Any) -> TrajectoryRun:
    """The learning run of ``prepared`` (one period, its design) from sample ``start_k``,
    starting from the table ``stored`` for its period (None: from zero)."""
    spec, ld = prepared.spec, prepared.design
    one = np.asarray(prepared.values, float)
    n = len(one)
    if ld is None or len(ld.filter) != n // 2 + 1:
        raise ValueError('a learning run needs the learning design of its period')
    initial = np.asarray(stored.correction_m) if stored is not None \
        and len(stored.correction_m) == n else None
    c = s.chain
    taps = s.two_dof_taps if s.two_dof_enabled else None
    offset = _feedforward_offset(prepared, one, taps is not None)
    first_ff = None
    p = reference_m
    r = one.clip(c.position_min_m, c.position_max_m)
    fade_from = _fade_from(r, p)
    if taps is not None:
        # period 0 from the present reference (exact preview, the full period after it);
        # periodic afterwards
        u = np.zeros(n) if initial is None else \
            initial.clip(-s.learning.max_correction_m, s.learning.max_correction_m)
        w = learning.fade_in_weights(n)
        r_ff = r if offset is None else r + offset
        r0 = r_ff + u if fade_from is None else learning.faded(r_ff, w, fade_from) + w * u
        first_ff = feedforward.apply(taps, np.concatenate([r0, r_ff + u]),
                                     before_m=p)[:n].tolist()
    learner = PeriodicLearner(run_id, spec.period_key(c.rate_hz), one, ld.filter, s.learning,
                              initial, taps, first_ff, (c.position_min_m, c.position_max_m),
                              stored.periods if stored is not None else 0, ld.settle_periods,
                              prepared.drift_m_per_sample, prepared.range_m,
                              fade_from_m=fade_from,
                              observed_ratio=None if fade_from is None else ld.observed_ratio,
                              ff_offset_m=offset, ff_offset_drift_m_per_sample=prepared
                              .feedforward_offset_drift_m_per_sample)
    total = (prepared.periods or s.learning.max_periods) * n
    return TrajectoryRun(run_id, spec, one.tolist(), start_k, None, n_samples=total,
                         learner=learner)
