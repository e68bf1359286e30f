"""What the nodes hold while the loop process owns the driver core and the control loop:
stand-ins that read the shared status block and carry every other call there as a request
(``loop_requests``), with the same methods as the objects they stand for (the protocols of
``core.loop_handle``, checked by mypy below)."""

from typing import Any

from piezo_compensation.core.control_loop import (
    ControlLoop,
    LoopCounters,
    LoopSettings,
    prepare_run,
)
from piezo_compensation.core.loop_handle import ControlLoopHandle, FaultOwner
from piezo_stage_driver.driver_core import ACTIVE, DriverCore, DriverCounters

from .loop_process import LoopProcess
from .loop_requests import (
    FaultTarget,
    LatchFault,
    LoadLearningTables,
    LoopProcessError,
    LoopWarning,
    ReadFaultReason,
    Request,
    ResetFault,
    RunSummary,
    SaveLearningTables,
    SetSettings,
    StartTrajectory,
    StopTrajectory,
)
from .loop_shared import DRIVER_COUNTERS, LOOP_COUNTERS


class _Remote:
    """What both stand-ins share: the fault of their object in the loop process (flag from the
    status block, the rest as requests) and calls whose callers (node callbacks) must not
    raise: an unanswered call returns ``default`` and says why in the node's events."""

    def __init__(self, proc: LoopProcess, target: FaultTarget, axis: int = 0) -> None:
        self._proc, self._target, self._axis = proc, target, axis

    def _quiet(self, default: Any, request: Request) -> Any:
        try:
            return self._proc.call(request)
        except LoopProcessError as exc:
            self._proc.events.append(LoopWarning(str(exc)))
            return default

    @property
    def fault(self) -> bool:
        slot = 'driver_fault' if self._target == 'driver' else 'loop_fault'
        return self._proc.status(slot, self._axis) > 0.0

    def _status(self, name: str) -> float:
        return self._proc.status(name, self._axis)

    @property
    def fault_reason(self) -> str:
        return self._quiet('(no answer)', ReadFaultReason(self._target, axis=self._axis)) \
            if self.fault else ''

    def reset_fault(self) -> str:
        return str(self._quiet('', ResetFault(self._target, axis=self._axis)))

    def latch_fault(self, reason: str) -> bool:
        return bool(self._quiet(False, LatchFault(self._target, reason, axis=self._axis)))


class RemoteDriverCore(_Remote):
    """The driver node's ``core`` while the loop process owns the real one: counters and
    state from the status block, fault reset / latch as requests."""

    def __init__(self, proc: LoopProcess, local: DriverCore, axis: int = 0) -> None:
        super().__init__(proc, 'driver', axis)
        self.cfg, self.ts = local.cfg, local.ts
        self.state = ACTIVE

    @property
    def n(self) -> DriverCounters:
        st = self._status
        return DriverCounters(**{f: int(st(f'driver.{f}')) for f in DRIVER_COUNTERS})

    @property
    def voltage_v(self) -> float:
        return self._status('voltage_v')


class RemoteLearningStore:
    def __init__(self, proc: LoopProcess, axis: int = 0) -> None:
        self._proc, self._axis = proc, axis

    def save(self, path: str) -> int:
        return int(self._proc.call(SaveLearningTables(path, axis=self._axis), timeout_s=10.0))

    def load(self, path: str, rate_hz: float) -> int:
        return int(self._proc.call(LoadLearningTables(path, rate_hz, axis=self._axis),
                                   timeout_s=10.0))


class RemoteControlLoop(_Remote):
    """The compensation node's ``loop`` while the loop process steps the real one: the same
    calls (``ControlLoopHandle``), each carried out there at a sample boundary (setpoints
    through shared memory)."""

    def __init__(self, proc: LoopProcess, local: ControlLoop, axis: int = 0) -> None:
        super().__init__(proc, 'controller', axis)
        self.rate_hz, self.ts, self.lockstep = local.rate_hz, local.ts, local.lockstep
        self.learning_store = RemoteLearningStore(proc, axis)
        # what the loop process runs with, mirrored here: runs are prepared against it
        self._settings = local.latest_settings

    @property
    def counters(self) -> LoopCounters:
        c = LoopCounters()
        for f in LOOP_COUNTERS:
            setattr(c, f, int(self._status(f'loop.{f}')))
        return c

    @property
    def gain_trim(self) -> float:
        return self._status('gain_trim')

    @property
    def latest_settings(self) -> LoopSettings:
        """The settings last requested (a stage's run is prepared against them)."""
        return self._settings

    @property
    def settings(self) -> LoopSettings:
        return self._settings

    def request(self, settings: LoopSettings) -> None:
        self._proc.call(SetSettings(settings, axis=self._axis))   # raises if refused there
        self._settings = settings

    def set_setpoint(self, position_m: float, age_s: float = 0.0) -> str:
        self._proc.set_setpoint(position_m, age_s, self._axis)
        return ''                     # a refusal comes back as a 'warn' event

    def start_trajectory(self, spec: Any, learn: bool = False, periods: int = 0) -> RunSummary:
        """Prepared here (waveform, learning design: scipy), started there."""
        prepared = prepare_run(self._settings, spec, learn, periods)
        summary: RunSummary = self._proc.call(StartTrajectory(prepared, axis=self._axis),
                                              timeout_s=10.0)
        return summary

    def stop_trajectory(self) -> None:
        self._quiet(None, StopTrajectory(axis=self._axis))


# What the nodes talk to, local or in the loop process: mypy checks the protocols here
CONTROL_LOOP_HANDLES: tuple[type[ControlLoopHandle], ...] = (ControlLoop, RemoteControlLoop)
FAULT_OWNERS: tuple[type[FaultOwner], ...] = (DriverCore, RemoteDriverCore, *CONTROL_LOOP_HANDLES)
