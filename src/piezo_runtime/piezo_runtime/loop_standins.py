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

    def __init__(self, proc: LoopProcess, target: FaultTarget) -> None:
        self._proc, self._target = proc, target

    def _quiet(self, default: Any, request: Request) -> Any:
        try:
            return self._proc.call(request)
        except LoopProcessError as exc:
            self._proc.events.append(LoopWarning(str(exc)))
            return default

    @property
    def fault(self) -> bool:
        slot = 'driver_fault' if self._target == 'driver' else 'loop_fault'
        return self._proc.status(slot) > 0.0

    @property
    def fault_reason(self) -> str:
        return self._quiet('(no answer)', ReadFaultReason(self._target)) if self.fault else ''

    def reset_fault(self) -> str:
        return str(self._quiet('', ResetFault(self._target)))

    def latch_fault(self, reason: str) -> bool:
        return bool(self._quiet(False, LatchFault(self._target, reason)))


class RemoteDriverCore(_Remote):
    """The driver node's ``core`` while the loop process owns the real one: counters and
    state from the status block, fault reset / latch as requests."""

    def __init__(self, proc: LoopProcess, local: DriverCore) -> None:
        super().__init__(proc, 'driver')
        self.cfg, self.ts = local.cfg, local.ts
        self.state = ACTIVE

    @property
    def n(self) -> DriverCounters:
        st = self._proc.status
        return DriverCounters(**{f: int(st(f'driver.{f}')) for f in DRIVER_COUNTERS})

    @property
    def voltage_v(self) -> float:
        return self._proc.status('voltage_v')


class RemoteLearningStore:
    def __init__(self, proc: LoopProcess) -> None:
        self._proc = proc

    def save(self, path: str) -> int:
        return int(self._proc.call(SaveLearningTables(path), timeout_s=10.0))

    def load(self, path: str, rate_hz: float) -> int:
        return int(self._proc.call(LoadLearningTables(path, rate_hz), timeout_s=10.0))


class RemoteControlLoop(_Remote):
    """The compensation node's ``loop`` while the loop process steps the real one: the same
    calls (``ControlLoopHandle``), each carried out there at a sample boundary (setpoints
    through shared memory)."""

    def __init__(self, proc: LoopProcess, local: ControlLoop) -> None:
        super().__init__(proc, 'controller')
        self.rate_hz, self.ts, self.lockstep = local.rate_hz, local.ts, local.lockstep
        self.learning_store = RemoteLearningStore(proc)
        # what the loop process runs with, mirrored here: runs are prepared against it
        self._settings = local.latest_settings

    @property
    def counters(self) -> LoopCounters:
        c = LoopCounters()
        for f in LOOP_COUNTERS:
            setattr(c, f, int(self._proc.status(f'loop.{f}')))
        return c

    @property
    def gain_trim(self) -> float:
        return self._proc.status('gain_trim')

    def request(self, settings: LoopSettings) -> None:
        self._proc.call(SetSettings(settings))       # raises if refused there
        self._settings = settings

    def set_setpoint(self, position_m: float, age_s: float = 0.0) -> str:
        self._proc.set_setpoint(position_m, age_s)
        return ''                     # a refusal comes back as a 'warn' event

    def start_trajectory(self, spec: Any, learn: bool = False, periods: int = 0) -> RunSummary:
        """Prepared here (waveform, learning design: scipy), started there."""
        prepared = prepare_run(self._settings, spec, learn, periods)
        return self._proc.call(StartTrajectory(prepared), timeout_s=10.0)

    def stop_trajectory(self) -> None:
        self._quiet(None, StopTrajectory())


# What the nodes talk to, local or in the loop process: mypy checks the protocols here
CONTROL_LOOP_HANDLES: tuple[type[ControlLoopHandle], ...] = (ControlLoop, RemoteControlLoop)
FAULT_OWNERS: tuple[type[FaultOwner], ...] = (DriverCore, RemoteDriverCore, *CONTROL_LOOP_HANDLES)
