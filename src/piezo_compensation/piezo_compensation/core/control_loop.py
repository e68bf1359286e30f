"""The controller of one stage, driven one sample at a time, without ROS.

:class:`ControlLoop` is what the compensation node does per sample: the reference (the
setpoint, a run of ``run_scheduler``, or a streamed setpoint through the preview FIR), a
parameter set taken at the sample boundary (``loop_settings.SettingsMailbox``), one step of
:class:`~.chain.CompensationChain`, supervision (``supervision``) and counters; it returns
the same preallocated :class:`StepRecord` each sample (``step_record``): no allocation.
The node, the offline experiment (``piezo_sim.offline``), the fuzz, reliability and soak
runs and the benchmarks drive this one class, so graph = offline to 1e-9 is a property of
the transport only. Faults: a detector, ``latch_fault()`` from outside (the stream watchdog)
or an exception in the step latch the chain's safe state until ``reset_fault()``; the
record's ``new_fault`` marks the step that latched one.
"""

import math

from . import feedforward, loop_state
from .chain import CompensationChain
from .learning import LearningStore, PeriodReport
from .loop_faults import LoopFaults
from .loop_runs import PreparedRun, TrajectoryRun, TrajectorySpec, prepare_run
from .loop_settings import LoopSettings, SettingsMailbox
from .run_scheduler import RunScheduler
from .snapshots import LoopSnapshot
from .step_record import LoopCounters, StepRecord
from .supervision import LoopSupervisor

# The loop's vocabulary, defined in the modules above and used with it everywhere
__all__ = ['ControlLoop', 'LoopCounters', 'LoopSettings', 'PreparedRun', 'StepRecord',
           'TrajectoryRun', 'TrajectorySpec', 'prepare_run']


class ControlLoop(LoopFaults):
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
        self.chain.latch.join(self, 'compensation')   # the chain's latch: hooks below
        self.record = StepRecord()
        self.setpoint_m = 0.0
        self.runs = RunScheduler()
        self._mailbox = SettingsMailbox()      # settings for the next sample boundary
        self.last_k = -1
        self._last_y = 0.0
        self._preview = self._make_preview(settings)

    @property
    def run(self) -> TrajectoryRun | None:
        """The run playing (None: the setpoint)."""
        return self.runs.run

    @property
    def learning_store(self) -> LearningStore:
        """The best learned table of each trajectory (``learning.LearningStore``)."""
        return self.runs.store

    # ------------------------------------------------------------ state as a value
    def snapshot(self) -> LoopSnapshot:
        """Everything the next samples depend on, as plain data (``loop_state``); take it
        between two steps."""
        return loop_state.take(self)

    @classmethod
    def from_snapshot(cls, s: LoopSnapshot) -> 'ControlLoop':
        """A loop whose next samples equal those of the loop ``s`` was taken from."""
        loop = cls(s.settings, s.lockstep)
        loop_state.restore(loop, s)
        return loop

    # ------------------------------------------------------------ outside the hot path
    def _make_preview(self, s: LoopSettings) -> feedforward.PreviewFir | None:
        return feedforward.PreviewFir(s.two_dof_taps, self.setpoint_m) \
            if s.preview_active else None

    def request(self, settings: LoopSettings) -> None:
        """Take ``settings`` (validated) at the next sample boundary, all at once; ValueError
        if this loop must not (``LoopSettings.refusal_for``: e.g. voltage limits that
        exclude the present output)."""
        why = settings.refusal_for(self.rate_hz, self.chain.limiter.last_v)
        if why:
            raise ValueError(why)
        self._mailbox.append(settings)

    def set_setpoint(self, position_m: float, age_s: float = 0.0) -> str:
        """The reference when no trajectory runs. Returns '' or why it was refused
        (``LoopSettings.setpoint_refusal``; the last valid setpoint is kept); ``age_s``:
        the message's stamp from now (0 for an unstamped one)."""
        why = self.settings.setpoint_refusal(position_m, age_s, self.setpoint_m)
        if why:
            self.counters.rejected_setpoints += 1
            return why
        run = self.runs.run
        if run is not None and self.last_k - run.start_k >= run.n_samples - 1:
            # its last sample is played: it ends now, not at the next sample, where its end
            # (the run's last point as the setpoint, ``_end_run``) would overwrite this one
            # (a scan right after a scan started from the old one's end, not its centre)
            self._end_run(run)
        self.setpoint_m = position_m
        run = self.run
        if run is not None and run.learner is not None:
            run.learner.taint('a setpoint message arrived')
        return ''

    def start_trajectory(self, spec: TrajectorySpec, learn: bool = False, periods: int = 0
                         ) -> TrajectoryRun:
        """Queue a run that starts at the next sample (ValueError on a bad spec). Its waveform
        and 2-DOF feedforward (exact preview) are computed here, never per sample. ``learn``:
        ``periods`` periods (0: ``learning.max_periods``) of iterative learning, from the
        table stored for this trajectory, if any (``duration_s`` is then not used)."""
        return self.start_prepared(prepare_run(self.latest_settings, spec, learn, periods))

    def start_prepared(self, prepared: PreparedRun, delay_samples: int = 0) -> TrajectoryRun:
        """``start_trajectory`` of a run prepared elsewhere (``prepare_run`` with the settings
        this loop will run with): numpy only, no waveform generation, no scipy.
        ``delay_samples``: the run starts that many samples after the next one (a stage's
        axes that start together while others play a lead-in: ``stage_loop``)."""
        return self.runs.queue(prepared, self.latest_settings,
                               self.last_k + 1 + delay_samples, self.chain.reference_m)

    def stop_trajectory(self) -> None:
        """Back to the setpoint reference at the next sample."""
        self.runs.stop()

    def service_learning(self) -> PeriodReport | None:
        """The learning work between samples: call after every ``step`` (cheap unless a
        period just ended). Returns the report of a finished period, or None. A learning
        run that ended leaves its best table in ``learning_store``."""
        return self.runs.service(self.last_k, self.rate_hz)

    def restart_stream(self) -> None:
        """The sample source starts counting from 0 again on purpose (the driver's fast
        loop, activated anew): not the 'stream restarted' fault of a source that restarted
        behind the controller's back."""
        self.last_k = -1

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
            rec.fill(self.chain, self._safe_output(), None, self._last_y)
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
            run = self.runs.run
            if run is not None and run.learner is not None:
                run.learner.taint('the parameters changed')
        y = self._measure(measured_m, adc_saturated)
        run = self._current_run(k)
        v = self._control(run, k, y)
        self._count_and_supervise(run)
        self.record.fill(self.chain, v, run, self._last_y)
        return True

    @property
    def latest_settings(self) -> LoopSettings:
        """The settings the next sample will run with (a pending request, or the present)."""
        return self._mailbox.latest(self.settings)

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
        runs = self.runs
        pending = runs.pending
        if pending is not None and k >= pending.start_k:
            runs.run, runs.pending = pending, None
        run = runs.run
        if run is not None and k - run.start_k >= run.n_samples:
            self._end_run(run)
            run = None
        lr = None if run is None else run.learner
        # a learning run freezes the trim; it bypasses the lag once it has observed
        bypass = lr is not None and not lr.observing
        chain = self.chain
        if bypass is not chain.lag_bypassed or (lr is not None) is not chain.trim.frozen:
            chain.set_learning_run(lr is not None, bypass)
        return run

    def _end_run(self, run: TrajectoryRun) -> None:
        if not run.open_loop:                          # the run's end is the new setpoint
            self.setpoint_m = run.values[-1] if run.learner is None else \
                run.learner.desired_m                  # the same, plus a drift's ramp
        self.runs.end()
        if self._preview is not None:
            self._preview.reset(self.setpoint_m)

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
        if (run is None or not run.open_loop) and chain.config.feedback_enabled \
                and not chain.latch.reason:
            reason = self.supervisor.loop(chain.error_m, chain.limiter.slew_limited)
            if reason:
                self._fault(reason)
        if run is not None and run.learner is not None and not run.learner.tainted:
            hit = chain.limit_hit()
            if hit:
                run.learner.taint(hit)
        self.counters.count_limits(chain)
