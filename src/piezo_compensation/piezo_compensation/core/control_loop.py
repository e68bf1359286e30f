"""The controller of one stage, driven one sample at a time, without ROS.

:class:`ControlLoop` is everything the compensation node does per sample: it picks the
reference (the latest setpoint, a built-in trajectory run with its exact 2-DOF preview, or a
streamed setpoint through the preview FIR), takes a pending parameter set at the sample
boundary, runs :class:`~.chain.CompensationChain` once, supervises the result
(:class:`~.supervision.LoopSupervisor`) and counts what happened. It returns one
:class:`StepRecord` per sample, the same preallocated object every time (valid until the
next step), so the per-sample path allocates nothing.

Who drives it: the compensation node (lockstep on ``displacement`` or a wall-clock timer),
the offline experiment (``piezo_sim.offline``), the fuzz and reliability tests, the soak
and the benchmarks. So the graph and the offline loop run the same code, and graph =
offline to 1e-9 is a property of the transport only.

Faults: any detector, ``latch_fault()`` from outside (the node's stream watchdog), or an
exception inside the step latches the chain's safe state (integrator frozen, output ramped
to the safe voltage) until ``reset_fault()``. The record's ``new_fault`` says that this step
latched one, so the caller can log it once.
"""

import math
from collections import deque

from . import feedforward
from .chain import CompensationChain
from .learning import LearningStore, PeriodicLearner, PeriodReport
from .loop_runs import (
    PreparedRun,
    TrajectoryRun,
    TrajectorySpec,
    learning_run,
    plain_run,
    prepare_run,
)
from .loop_settings import LoopSettings
from .snapshots import LoopSnapshot
from .step_record import LoopCounters, StepRecord
from .supervision import LoopSupervisor

# The loop's vocabulary, defined in the modules above and used with it everywhere
__all__ = ['ControlLoop', 'LoopCounters', 'LoopSettings', 'PreparedRun', 'StepRecord',
           'TrajectoryRun', 'TrajectorySpec', 'prepare_run']

SETPOINT_MAX_ABS_M = 1.0        # a finite number beyond 1 m is no position of a piezo stage


class ControlLoop:
    """The compensation node's controller without ROS (see the module docstring).

    ``lockstep`` True: a repeated sample index is a duplicate and is not stepped again (the
    simulator re-sent it); False (wall clock): the latest sample is stepped on every tick.
    """

    def __init__(self, settings: LoopSettings, lockstep: bool = True) -> None:
        self.settings = settings
        self.lockstep = lockstep
        self.rate_hz = settings.chain.rate_hz
        self.ts = 1.0 / self.rate_hz
        self.chain = CompensationChain(settings.chain)
        self.supervisor = LoopSupervisor(settings.supervision, self.ts)
        self.counters = LoopCounters()
        self.record = StepRecord()
        self.setpoint_m = 0.0
        self.run: TrajectoryRun | None = None
        self._pending_run: TrajectoryRun | None = None
        # Settings requested for the next sample boundary: a one-slot mailbox (deque
        # append and popleft are atomic), so a request from the executor thread while the
        # fast loop's thread steps is never lost or half taken.
        self._mailbox: deque[LoopSettings] = deque(maxlen=1)
        self._next_run_id = 1
        self.last_k = -1
        self._last_y = 0.0
        self._preview = self._make_preview(settings)
        self.learning_store = LearningStore()
        self._ended_learner: PeriodicLearner | None = None

    # ------------------------------------------------------------ state as a value
    def snapshot(self) -> LoopSnapshot:
        """Everything the next samples depend on, as plain data (``snapshots``); take it
        between two steps."""
        pending = self._mailbox[0] if self._mailbox else None
        ended = self._ended_learner
        return LoopSnapshot(
            self.settings, pending, self.lockstep, self.chain.snapshot(),
            self.supervisor.state(), tuple(self.counters.as_dict().items()), self.setpoint_m,
            self.last_k, self._last_y, self._next_run_id,
            None if self._preview is None else self._preview.state(),
            None if self.run is None else self.run.snapshot(),
            None if self._pending_run is None else self._pending_run.snapshot(),
            None if ended is None else ended.snapshot(),
            tuple(self.learning_store.tables.values()))

    @classmethod
    def from_snapshot(cls, s: LoopSnapshot) -> 'ControlLoop':
        """A loop whose next samples equal those of the loop ``s`` was taken from."""
        loop = cls(s.settings, s.lockstep)
        loop.chain.restore(s.chain)
        loop.supervisor.restore(s.supervisor)
        for name, value in s.counters:
            setattr(loop.counters, name, value)
        loop.setpoint_m, loop.last_k, loop._last_y = s.setpoint_m, s.last_k, s.last_y_m
        loop._next_run_id = s.next_run_id
        loop._preview = loop._make_preview(s.settings)
        if loop._preview is not None and s.preview is not None:
            loop._preview.restore(s.preview)
        loop.run = None if s.run is None else TrajectoryRun.from_snapshot(s.run)
        loop._pending_run = None if s.pending_run is None else \
            TrajectoryRun.from_snapshot(s.pending_run)
        loop._ended_learner = None if s.ended_learner is None else \
            PeriodicLearner.from_snapshot(s.ended_learner)
        for table in s.tables:
            loop.learning_store.put(table)
        if s.pending_settings is not None:
            loop._mailbox.append(s.pending_settings)
        return loop

    # ------------------------------------------------------------ outside the hot path
    def _make_preview(self, s: LoopSettings) -> feedforward.PreviewFir | None:
        return feedforward.PreviewFir(s.two_dof_taps, self.setpoint_m) \
            if s.preview_active else None

    def request(self, settings: LoopSettings) -> None:
        """Take ``settings`` (validated) at the next sample boundary, all at once.

        Refused (ValueError) if its voltage limits exclude the present output: the clamp
        would then move the output by more than the slew limit in one sample. Such limits
        are reached by moving the stage (or the limits) step by step.
        """
        if settings.chain.rate_hz != self.rate_hz:
            raise ValueError('rate_hz is read-only')
        settings.learning.validated(self.rate_hz)
        lim = settings.chain.limits
        v = self.chain.limiter.last_v
        if not lim.voltage_min_v <= v <= lim.voltage_max_v:
            raise ValueError(f'limits.voltage_min_v..voltage_max_v = {lim.voltage_min_v:g}..'
                             f'{lim.voltage_max_v:g} V exclude the present output {v:.3f} V '
                             '(the output would jump past the slew limit); move the stage '
                             'inside the new range first')
        self._mailbox.append(settings)

    def set_setpoint(self, position_m: float, age_s: float = 0.0) -> str:
        """The reference when no trajectory runs. Returns '' or why it was refused (the
        last valid setpoint is kept): not finite, beyond 1 m, or stamped more than
        ``setpoint_max_age_s`` away from now (``age_s``; 0 for an unstamped message)."""
        if not (position_m == position_m and abs(position_m) <= SETPOINT_MAX_ABS_M):
            self.counters.rejected_setpoints += 1
            return (f'setpoint {position_m!r} rejected (not a finite position in m); '
                    f'last valid {self.setpoint_m:g} m kept')
        max_age = self.settings.setpoint_max_age_s
        if not -max_age <= age_s <= max_age:
            self.counters.rejected_setpoints += 1
            return f'setpoint rejected: stamp {age_s:+.3f} s from now (limit {max_age:g} s)'
        self.setpoint_m = position_m
        run = self.run
        if run is not None and run.learner is not None:
            run.learner.taint('a setpoint message arrived')
        return ''

    def start_trajectory(self, spec: TrajectorySpec, learn: bool = False, periods: int = 0
                         ) -> TrajectoryRun:
        """Queue a run that starts at the next sample; raises ValueError on a bad spec.

        The waveform (and its 2-DOF feedforward, by one convolution of the whole run: exact
        preview) is computed here, never in the per-sample path. ``learn``: ``periods``
        periods (0: ``learning.max_periods``) with iterative learning (``learning.py``),
        starting from the table stored for this trajectory, if any; ``duration_s`` is then
        not used.
        """
        return self.start_prepared(prepare_run(self.latest_settings, spec, learn, periods))

    def start_prepared(self, prepared: PreparedRun, delay_samples: int = 0) -> TrajectoryRun:
        """``start_trajectory`` of a run prepared elsewhere (``prepare_run`` with the settings
        this loop will run with): numpy only, no waveform generation, no scipy.
        ``delay_samples``: the run starts that many samples after the next one (a stage's
        axes that start together while others play a lead-in: ``stage_loop``)."""
        start_k = self.last_k + 1 + delay_samples
        if prepared.learn:
            key = prepared.spec.period_key(self.rate_hz)
            run = learning_run(prepared, self.latest_settings, self._next_run_id, start_k,
                               self.chain.reference_m, self.learning_store.get(key))
        else:
            run = plain_run(prepared, self.latest_settings, self._next_run_id, start_k,
                            self.chain.reference_m)
        self._next_run_id += 1
        self._pending_run = run
        return run

    def stop_trajectory(self) -> None:
        """Back to the setpoint reference at the next sample."""
        if self.run is not None and self.run.learner is not None:
            self._ended_learner = self.run.learner
        self.run = self._pending_run = None

    def service_learning(self) -> PeriodReport | None:
        """The learning work between samples: call after every ``step`` (cheap unless a
        period just ended). Returns the report of a finished period, or None. A learning
        run that ended leaves its best table in ``learning_store``."""
        report = None
        run = self.run
        lr = run.learner if run is not None else self._ended_learner
        if lr is not None and lr.due:
            report = lr.finish_period()
        if run is not None and lr is not None \
                and self.last_k >= run.start_k + run.n_samples - 1:
            self._store(lr)                          # its last sample has been stepped
        ended = self._ended_learner
        if ended is not None:
            self._ended_learner = None
            self._store(ended)
        return report

    def _store(self, lr: PeriodicLearner) -> None:
        if lr.history and not lr.stored and lr.best_erms < float('inf'):   # learned
            lr.stored = True
            self.learning_store.put(lr.best_table(self.rate_hz))

    def latch_fault(self, reason: str) -> bool:
        """Safe state until ``reset_fault``; True if this latched a new fault."""
        new = not self.chain.fault
        if new:
            self.counters.faults += 1
        self.chain.latch_fault(reason)
        return new

    def restart_stream(self) -> None:
        """The sample source starts counting from 0 again on purpose (the driver's fast
        loop, activated anew): not the 'stream restarted' fault of a source that restarted
        behind the controller's back."""
        self.last_k = -1

    def reset_fault(self) -> str:
        """Clear a latched fault; returns the reason it had ('' if none)."""
        reason = self.chain.fault_reason
        self.chain.reset_fault()
        self.supervisor.reset()
        return reason

    @property
    def fault(self) -> bool:
        return self.chain.fault

    @property
    def fault_reason(self) -> str:
        return self.chain.fault_reason

    @property
    def gain_trim(self) -> float:
        """The stage's gain against the model as the trim estimates it; NaN while off."""
        return self.chain.trim.gain if self.chain.config.gain_trim.enabled else math.nan

    # ------------------------------------------------------------ the hot path
    def step(self, k: int, measured_m: float, adc_saturated: bool = False) -> StepRecord | None:
        """One sample: measurement ``measured_m`` [m] of sample ``k`` in, the record out
        (``record.voltage_v`` for the DAC: finite, within limits and slew). None for a
        duplicate sample in lockstep (already stepped)."""
        rec = self.record
        rec.new_fault = False
        rec.sample_index = k
        rec.measured_m = measured_m
        try:
            if not self._step(k, measured_m, adc_saturated):
                return None
        except Exception as exc:  # noqa: BLE001 - the boundary: never let the loop die
            self._fault(f'exception in the control step: {exc!r}')
            self._fill(self._safe_output(), None)
        return rec

    def _safe_output(self) -> float:
        """After an exception: one slew-limited step towards the safe voltage through the
        last stage alone (the chain itself may be what failed); hold if even that fails."""
        lim = self.chain.limiter
        try:
            v = lim.step(self.chain.config.safe_voltage_v)
        except Exception:  # noqa: BLE001 - nothing left to try: the DAC keeps its value
            v = lim.last_v
        self.chain.voltage_v = v
        return v

    def _fault(self, reason: str) -> None:
        if self.latch_fault(reason):
            self.record.new_fault = True

    def _step(self, k: int, measured_m: float, adc_saturated: bool) -> bool:
        c = self.counters
        last = self.last_k
        if k == last and self.lockstep:
            c.duplicate_samples += 1
            return False
        if last >= 0 and k > last + 1:
            c.missed_samples += k - last - 1
        elif k < last:
            # The source started counting again (a restarted sim or driver): the plant's
            # state no longer matches the controller's, so stop until reset.
            self._fault(f'displacement stream restarted (sample {k} after {last})')
        self.last_k = k
        c.samples += 1
        if self._mailbox:
            self._take_pending(self._mailbox.popleft())
            if self.run is not None and self.run.learner is not None:
                self.run.learner.taint('the parameters changed')
        y = self._measure(measured_m, adc_saturated)
        run = self._current_run(k)
        v = self._control(run, k, y)
        self._count_and_supervise(run)
        self._fill(v, run)
        return True

    @property
    def latest_settings(self) -> LoopSettings:
        """The settings the next sample will run with (a pending request, or the present)."""
        try:
            return self._mailbox[0]
        except IndexError:               # none pending (or taken by the loop just now)
            return self.settings

    def _take_pending(self, s: LoopSettings) -> None:
        self.chain.apply(s.chain)
        self.supervisor.set_limits(s.supervision)
        self.settings = s
        self._preview = self._make_preview(s)

    def _measure(self, measured_m: float, adc_saturated: bool) -> float:
        finite = measured_m - measured_m == 0.0         # False for NaN and +-inf
        if finite:
            self._last_y = measured_m
        else:
            self.counters.rejected_samples += 1
        reason = self.supervisor.measurement(finite, adc_saturated)
        if reason:
            self._fault(reason)
        return self._last_y

    def _current_run(self, k: int) -> TrajectoryRun | None:
        pending = self._pending_run
        if pending is not None and k >= pending.start_k:
            self.run, self._pending_run = pending, None
        run = self.run
        if run is not None and k - run.start_k >= run.n_samples:
            if not run.open_loop:                      # the run's end is the new setpoint
                self.setpoint_m = run.values[-1] if run.learner is None else \
                    run.learner.desired_m              # the same, plus a drift's ramp
            if run.learner is not None:
                self._ended_learner = run.learner
            self.run = run = None
            if self._preview is not None:
                self._preview.reset(self.setpoint_m)
        lr = None if run is None else run.learner
        # a learning run freezes the trim; it bypasses the lag once it has observed
        bypass = lr is not None and not lr.observing
        chain = self.chain
        if bypass is not chain.lag_bypassed or (lr is not None) is not chain.trim.frozen:
            chain.set_learning_run(lr is not None, bypass)
        return run

    def _control(self, run: TrajectoryRun | None, k: int, y: float) -> float:
        chain = self.chain
        if run is not None:
            i = k - run.start_k
            if run.open_loop:
                return chain.step_voltage(run.values[i], y)
            lr = run.learner
            if lr is not None:
                ff = lr.step(y)
                return chain.step(lr.desired_m, y, ff, lr.correction_m)
            return chain.step(run.values[i], y, run.ff[i] if run.ff is not None else None)
        if self._preview is not None:
            ref, ff = self._preview.step(self.setpoint_m)
            return chain.step(ref, y, ff)
        return chain.step(self.setpoint_m, y)

    def _count_and_supervise(self, run: TrajectoryRun | None) -> None:
        chain = self.chain
        lim = chain.limiter
        if (run is None or not run.open_loop) and chain.config.feedback_enabled \
                and not chain.fault:
            reason = self.supervisor.loop(chain.error_m, lim.slew_limited)
            if reason:
                self._fault(reason)
        c = self.counters
        if run is not None and run.learner is not None and not run.learner.tainted and (
                chain.fault or lim.saturated_high or lim.saturated_low or lim.slew_limited
                or chain.position_limited):
            run.learner.taint(_limit_hit(chain))
        if lim.saturated_high or lim.saturated_low:
            c.saturated_samples += 1
        if lim.slew_limited:
            c.slew_limited_samples += 1
        if chain.position_limited:
            c.position_limited_samples += 1

    def _fill(self, v: float, run: TrajectoryRun | None) -> None:
        chain = self.chain
        lim = chain.limiter
        rec = self.record
        rec.run_id = run.run_id if run is not None else 0
        lr = run.learner if run is not None else None
        if lr is None:
            rec.reference_m = chain.reference_m
            rec.error_m = chain.error_m
            rec.learned_m = 0.0
        else:   # the user's reference; the correction the learning added to it apart
            rec.reference_m = lr.desired_m
            rec.error_m = lr.desired_m - self._last_y
            rec.learned_m = lr.correction_m
        rec.pi_output_m = chain.pi_output_m
        rec.notch_output_m = chain.notch_output_m
        rec.voltage_v = v
        rec.open_loop = run is not None and run.open_loop
        rec.voltage_saturated = lim.saturated_high or lim.saturated_low
        rec.slew_limited = lim.slew_limited
        rec.position_limited = chain.position_limited
        rec.fault = chain.fault
        rec.fault_reason = chain.fault_reason


def _limit_hit(chain: CompensationChain) -> str:
    """Why a learning period is discarded (called once a period at most: the first hit)."""
    lim = chain.limiter
    if chain.fault:
        return f'fault: {chain.fault_reason}'
    if lim.saturated_high or lim.saturated_low:
        return 'the voltage limit was hit'
    if lim.slew_limited:
        return 'the slew limit was hit'
    return 'the reference was clamped to the position limits'
