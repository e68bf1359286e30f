"""The controller of a stage of several axes: one :class:`~.control_loop.ControlLoop` per
axis, stepped on one sample index, with one fault for the whole stage; without ROS.

Why one object and not N loops side by side: a raster needs its axes to start on the same
sample and to stay on it, a stage setpoint must reach every axis in the same sample (never
x of one vector with y of the other), and a fault on one axis must stop every axis: the
other axes' controllers would otherwise go on driving a stage whose one axis is ramping
down, and a scan would carry on with a hole in it.

- ``step(k, measured_m, saturated)``: every axis' loop with the same ``k``. The axes hold
  one fault latch (``piezo_common.fault_latch``): a fault one axis latches is every axis'
  at once, its reason naming the axis it came from ("axis y: ..."). An axis stepped
  before the one that faulted ramps from the next sample, one after it from this one.
- ``set_setpoints({axis: m})``: all or nothing; checked for every axis first.
- ``start(StageRun)``: every axis' run queued at the same next sample index.
- ``reset_fault()``: one reset for the stage; every axis resumes.

The per-sample cost is the axes' steps (the shared latch costs nothing per sample).
"""

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from numpy import ndarray
from piezo_common.fault_latch import FaultLatch, share_one_latch

from .control_loop import ControlLoop, PreparedRun, StepRecord, TrajectorySpec, prepare_run
from .coupling import CouplingModel, decoupled_periods, decoupled_references
from .scans import check_slew, check_tables

MAX_AXES = 3
AXIS_NAME_CHARS = set('abcdefghijklmnopqrstuvwxyz0123456789_')


def check_axis_names(axes: Sequence[str]) -> None:
    """1 to 3 distinct names of lower-case letters, digits and '_' (ROS name tokens)."""
    if not 1 <= len(axes) <= MAX_AXES:
        raise ValueError(f'a stage has 1 to {MAX_AXES} axes, not {len(axes)}: {list(axes)}')
    if len(set(axes)) != len(axes):
        raise ValueError(f'axis names must differ: {list(axes)}')
    for a in axes:
        if not a or not set(a) <= AXIS_NAME_CHARS or a[0].isdigit():
            raise ValueError(f'axis name {a!r}: lower-case letters, digits and _, '
                             'not starting with a digit')


def setpoint_vector(axes: Sequence[str], positions_m: Mapping[str, float]
                    ) -> tuple[list[float], str]:
    """A stage setpoint by axis name as one position per axis in ``axes``' order, and ''
    (or [] and why not: an axis unknown or missing, a position that is not a number)."""
    missing = [a for a in axes if a not in positions_m]
    unknown = [a for a in positions_m if a not in axes]
    if unknown or missing:
        return [], ('stage setpoint refused: ' +
                    (f'unknown axis {", ".join(unknown)}; ' if unknown else '') +
                    (f'no position for {", ".join(missing)}; ' if missing else '') +
                    f'the stage has {", ".join(axes)}')
    for a in axes:
        if not isinstance(positions_m[a], (int, float)):
            return [], (f'stage setpoint refused: axis {a}: {positions_m[a]!r} is not a '
                        'finite position')
    return [float(positions_m[a]) for a in axes], ''


def first_own_reason(axes: tuple[str, ...], reasons: list[str]) -> str:
    """The stage's fault from its axes' reasons as each reads it. On one latch every part
    but the one that latched reads the stage's reason ("axis a: ..."): the first such;
    else (one axis' view alone) the first own reason, named by its axis; '' if none."""
    named = next((r for r in reasons if r.startswith('axis ')), '')
    if named:
        return named
    return next((f'axis {a}: {r}' for a, r in zip(axes, reasons) if r), '')


@dataclass(frozen=True)
class StageRun:
    """A trajectory of the stage: per axis a table [m] of one common length; an axis that
    learns plays ``learn_tables[axis]`` (one period) ``periods`` times, which must make the
    same length. A scan gives its ``line_rate_hz``: its tables are then checked against the
    slew limit (a refusal names the highest line rate that fits); a plain table is not (its
    edges may be meant, as a step's are; the last stage limits the slew all the same)."""

    tables: Mapping[str, ndarray]
    learn_axes: tuple[str, ...] = ()
    periods: int = 0
    decoupling: CouplingModel | None = None
    dynamic_decoupling: bool = False
    line_rate_hz: float = 0.0
    name: str = 'table'
    learn_tables: Mapping[str, ndarray] = field(default_factory=dict)
    # a learning axis whose table is its period repeated on a ramp (a raster's slow axis:
    # ``RasterScan.slow_period``): the ramp's slope [m/sample]
    learn_drift: Mapping[str, float] = field(default_factory=dict)


class StageLoop:
    """N axes' loops on one sample index and one fault (module docstring)."""

    def __init__(self, axes: Sequence[str], loops: Sequence[ControlLoop]) -> None:
        check_axis_names(axes)
        if len(axes) != len(loops):
            raise ValueError(f'{len(loops)} loops for axes {list(axes)}')
        if len({loop.rate_hz for loop in loops}) != 1:
            raise ValueError('every axis of a stage runs at one rate')
        self.axes = tuple(axes)
        self.loops = list(loops)
        self.rate_hz = loops[0].rate_hz
        self.records: list[StepRecord | None] = [None] * len(loops)
        # one latch for every axis: the loops' own if they hold one already (a fast loop
        # of the stage joined them and their drivers, or this is another view of a stage,
        # ``StageNode.planner``), else a new one naming each axis. Stand-ins of loops that
        # run in a loop process have no latch here: theirs is there.
        latches = [getattr(loop, 'latch', None) for loop in self.loops]
        self._local = all(isinstance(x, FaultLatch) for x in latches)
        first = latches[0]
        if isinstance(first, FaultLatch) and self._local and \
                (not first.shared or any(x is not first for x in latches)):
            share_one_latch([(loop, f'axis {a}') for a, loop in zip(self.axes, self.loops)])

    @property
    def latch(self) -> FaultLatch:
        """The stage's one fault (read from the loops: a fast loop may join them anew)."""
        return self.loops[0].latch

    @property
    def fault_reason(self) -> str:
        """'' or the stage's fault: "axis a: reason" (a fast loop's: "axis a: driver: ...";
        over stand-ins, the first axis' own reason as the loop process reports it)."""
        if not self._local:
            return first_own_reason(self.axes, [loop.fault_reason for loop in self.loops])
        return self.latch.stage_reason

    @property
    def faults(self) -> int:
        return self.latch.latches

    def loop(self, axis: str) -> ControlLoop:
        return self.loops[self._index(axis)]

    def _index(self, axis: str) -> int:
        try:
            return self.axes.index(axis)
        except ValueError:
            raise ValueError(f'unknown axis {axis!r}: the stage has '
                             f'{", ".join(self.axes)}') from None

    # ------------------------------------------------------------ the hot path
    def step(self, k: int, measured_m: Sequence[float], saturated: Sequence[bool]
             ) -> list[StepRecord | None]:
        """Sample ``k`` of every axis; the records in axis order (valid until the next
        step; None for an axis that saw ``k`` already, lockstep)."""
        recs = self.records
        for i, loop in enumerate(self.loops):
            recs[i] = loop.step(k, measured_m[i], saturated[i])
        return recs

    # ------------------------------------------------------------ between samples
    @property
    def fault(self) -> bool:
        return bool(self.fault_reason)

    def latch_fault(self, axis: str, reason: str) -> None:
        """A fault from outside (an axis' DAC, its stream watchdog): the whole stage."""
        self.loops[self._index(axis)].latch_fault(reason)

    def reset_fault(self) -> str:
        """One reset for the stage; returns the reason it had ('' if none)."""
        if not self._local:
            reason = self.fault_reason
            self.loops[0].reset_fault()            # the loop process' one latch: all axes
            return reason
        return self.latch.reset()

    def set_setpoints(self, positions_m: Mapping[str, float]) -> str:
        """Every axis' setpoint for the next sample, or none: '' or why not. Every axis
        must be named once; positions finite and within each axis' position limits."""
        vector, why = setpoint_vector(self.axes, positions_m)
        return why or self.set_setpoint_vector(vector)

    def set_setpoint_vector(self, positions_m: Sequence[float]) -> str:
        """``set_setpoints`` with one position per axis in axis order (what a stage
        setpoint across a process boundary carries: ``loop_shared.SeqlockVector``): all or
        nothing; '' or why not. No allocation on success."""
        if len(positions_m) != len(self.loops):
            return (f'stage setpoint refused: {len(self.loops)} axes and '
                    f'{len(positions_m)} positions')
        i = 0
        for loop in self.loops:
            p = positions_m[i]
            c = loop.settings.chain
            if not math.isfinite(p):
                return (f'stage setpoint refused: axis {self.axes[i]}: {p!r} is not a finite '
                        'position')
            if not c.position_min_m <= p <= c.position_max_m:
                return (f'stage setpoint refused: axis {self.axes[i]}: {p:g} m outside '
                        f'{c.position_min_m:g}..{c.position_max_m:g} m')
            i += 1
        i = 0
        for loop in self.loops:
            reason = loop.set_setpoint(positions_m[i])
            if reason:                      # cannot happen after the checks above
                raise RuntimeError(reason)
            i += 1
        return ''

    def lead_in_samples(self) -> int:
        """Samples a stage run holds its first point before the scan proper: the longest
        preview of the axes' 2-DOF inverses (its taps before the centre). Without them the
        feedforward cannot act before the first sample, and the stage's non-minimum-phase
        response makes a scan that starts at speed first move the wrong way (the simulated
        stage: -1.5 um at the start of a 100 Hz raster)."""
        lead = 0
        for loop in self.loops:
            s = loop.latest_settings
            if s.two_dof_enabled:
                lead = max(lead, (len(s.two_dof_taps) - 1) // 2)
        return lead

    def prepare(self, run: StageRun) -> tuple[dict[str, PreparedRun], int]:
        """Every axis' prepared run and the lead-in (``lead_in_samples``), checked: unknown
        axes, tables of different lengths, slew, a learning axis whose periods do not make
        the tables' length. ValueError, nothing queued."""
        n = check_tables(run.tables, self.axes)
        for a in run.learn_axes:
            self._check_learning_axis(run, a, n)
        self._check_slew(run)
        ff_refs: dict[str, ndarray] = {}
        ff_periods: dict[str, tuple[ndarray, float]] = {}
        if run.decoupling is not None:
            self._check_decoupling(run)
            if run.learn_axes:      # then every axis with a table learns
                ff_periods = decoupled_periods(
                    {a: np.asarray(run.learn_tables[a], float) for a in run.learn_axes},
                    run.learn_drift, run.decoupling, self.rate_hz, run.dynamic_decoupling)
            else:
                ff_refs = decoupled_references(
                    {a: np.asarray(t, float) for a, t in run.tables.items()},
                    run.decoupling, self.rate_hz, run.dynamic_decoupling)
        lead = self.lead_in_samples()
        prepared = {}
        for a, table in run.tables.items():
            if a in run.learn_axes:
                prepared[a] = self._learning_axis_run(run, a, ff_periods.get(a))
                continue
            values = _with_lead_in(np.asarray(table, float), lead)
            spec = TrajectorySpec('table', samples=tuple(values.tolist()))
            p = prepare_run(self.loop(a).latest_settings, spec)
            if a in ff_refs:
                p = PreparedRun(p.spec, p.values,
                                feedforward_reference_m=_with_lead_in(ff_refs[a], lead))
            prepared[a] = p
        return prepared, lead

    def _learning_axis_run(self, run: StageRun, a: str,
                           ff_period: tuple[ndarray, float] | None) -> PreparedRun:
        """Axis ``a``'s learning run: its period, its drift, the range of its table and,
        decoupled, one period of what its feedforward tracks and that ramp's extra slope."""
        spec = TrajectorySpec('table', samples=tuple(float(x) for x in run.learn_tables[a]))
        p = prepare_run(self.loop(a).latest_settings, spec, True, run.periods)
        t = np.asarray(run.tables[a], float)
        p = replace(p, drift_m_per_sample=float(run.learn_drift.get(a, 0.0)),
                    range_m=float(t.max() - t.min()))
        if ff_period is not None:
            p = replace(p, feedforward_reference_m=ff_period[0],
                        feedforward_offset_drift_m_per_sample=ff_period[1])
        return p

    def _check_slew(self, run: StageRun) -> None:
        """A scan must be followable, not cut: every table within its axis' slew limit."""
        if run.line_rate_hz <= 0.0:
            return
        for a, table in run.tables.items():
            c = self.loop(a).settings.chain
            h = c.hysteresis
            check_slew(a, np.asarray(table, float), self.rate_hz,
                       h.voltage_scale_v / h.position_scale_m,
                       c.limits.slew_rate_v_per_s, run.line_rate_hz)

    def _check_decoupling(self, run: StageRun) -> None:
        """Decoupling acts through the 2-DOF feedforward of every axis with a table; in a
        learning run, on the periods the axes repeat, so every such axis must learn."""
        off = [a for a in run.tables if not self.loop(a).latest_settings.two_dof_enabled]
        if off:
            raise ValueError(f'decoupling acts through the 2-DOF feedforward: axis '
                             f'{", ".join(off)} has two_dof.enabled false')
        if run.learn_axes:
            still = [a for a in run.tables if a not in run.learn_axes]
            if still:
                raise ValueError(f'a decoupled learning run decouples the periods its axes '
                                 f'repeat: axis {", ".join(still)} has a table and does not '
                                 'learn')

    @staticmethod
    def _check_learning_axis(run: StageRun, a: str, n: int) -> None:
        """A learning axis plays its period (on its drift's ramp): that must be its table."""
        if a not in run.tables:
            raise ValueError(f'learn axis {a!r} has no table')
        one = run.learn_tables.get(a)
        periods = max(run.periods, 1)
        if one is None or len(one) * periods != n:
            raise ValueError(f'axis {a}: a learning axis needs one period whose '
                             f'{periods} repeats make the {n} samples')
        played = np.tile(np.asarray(one, float), periods) + \
            float(run.learn_drift.get(a, 0.0)) * np.arange(n)
        table = np.asarray(run.tables[a], float)
        if not np.allclose(played, table, rtol=0.0, atol=1e-12):
            k = int(np.argmax(np.abs(played - table)))
            raise ValueError(f'axis {a}: its table is not its period repeated (on its drift): '
                             f'sample {k} is {table[k]:.6g} m, the learning run would play '
                             f'{played[k]:.6g} m')

    def start(self, run: StageRun) -> int:
        """Queue every axis' run; returns the sample index of the scan's first sample, the
        same on every axis (after the lead-in, which axes that learn spend holding their
        first point). Axes without a table keep their setpoint."""
        return self.start_prepared(run, *self.prepare(run))

    def start_prepared(self, run: StageRun, prepared: Mapping[str, PreparedRun], lead: int
                       ) -> int:
        """``start`` of a run prepared elsewhere (``prepare``: scipy-free but slow, kept out
        of a real-time loop's thread); called between two samples: every axis is queued
        against the same last sample index."""
        for a in run.learn_axes:
            self.loop(a).set_setpoint(float(run.learn_tables[a][0]))
        starts = {a: self.loop(a).start_prepared(p, lead if p.learn else 0).start_k +
                  (0 if p.learn else lead) for a, p in prepared.items()}
        if len(set(starts.values())) != 1:       # the loops stepped apart: a defect
            raise RuntimeError(f'axes would start on different samples: {starts}')
        return next(iter(starts.values()))


def _with_lead_in(table: ndarray, lead: int) -> ndarray:
    return np.concatenate([np.full(lead, table[0]), table]) if lead else table
