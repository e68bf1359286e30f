"""The loop process's boundary: one request type per operation, and what each answers.

Why typed: the nodes and the loop process are two programs that meet only here. A request
names its operation by its type, carries its arguments as fields, and is carried out in the
loop process by the one handler of that type (``loop_server._HANDLERS``);
the answer is a plain value (``RunSummary`` for a trajectory, never the live object). A
type the loop process does not know, or one that does not unpickle there, is refused with a
:class:`LoopProcessError` that names it and lists the ones it knows.

No rclpy, no scipy: both processes import this.
"""

from dataclasses import dataclass, field
from typing import Any, Literal, Protocol, runtime_checkable

# Whose fault a fault request is about. One reset clears both (``FastLoop._one_fault``);
# the target says which side's service the user called.
FaultTarget = Literal['driver', 'controller']


class LoopProcessError(ValueError):
    """The loop process did not answer (gone, busy beyond the timeout) or refused a request
    it does not know. A ValueError: the nodes refuse the request that met it, as they refuse
    a bad value."""


@dataclass(frozen=True)
class Request:
    """Base of every request (carried pickled, answered at a tick boundary). ``axis``: the
    index of the axis whose core, control loop or backend it is about, in the loop
    process's axis order (0 for a loop of one axis; requests about the stage ignore it)."""
    axis: int = field(default=0, kw_only=True)


@dataclass(frozen=True)
class Stop(Request):
    """Ramp to the safe voltage and hand the state back (answered by ``stopped``)."""


@dataclass(frozen=True)
class ReadFaultReason(Request):
    target: FaultTarget              # -> str ('' when none is latched)


@dataclass(frozen=True)
class ResetFault(Request):
    target: FaultTarget              # -> str: the reason that was latched


@dataclass(frozen=True)
class LatchFault(Request):
    target: FaultTarget
    reason: str                      # -> bool: a new fault was latched


@dataclass(frozen=True)
class SetSettings(Request):
    settings: Any                    # LoopSettings, taken at the next sample -> None


@dataclass(frozen=True)
class ReadSettings(Request):
    """-> the LoopSettings in force."""


@dataclass(frozen=True)
class StartTrajectory(Request):
    """A run prepared by the node (``control_loop.prepare_run``: waveform, learning design),
    so the loop process generates nothing and loads no scipy -> RunSummary."""
    prepared: Any                    # PreparedRun


@dataclass(frozen=True)
class StopTrajectory(Request):
    """Back to the setpoint at the next sample -> None."""


@dataclass(frozen=True)
class SaveLearningTables(Request):
    path: str                        # -> int: tables written


@dataclass(frozen=True)
class LoadLearningTables(Request):
    path: str
    rate_hz: float                   # -> int: tables read


@dataclass(frozen=True)
class StartStageRun(Request):
    """Every axis' run of a stage, prepared by the node (``StageLoop.prepare``), queued
    between two ticks on every axis (``StageLoop.start_prepared``) -> int: the sample
    index of the scan's first sample, the same on every axis."""
    run: Any                         # StageRun
    prepared: Any                    # {axis: PreparedRun}
    lead: int


@dataclass(frozen=True)
class LatchStageFault(Request):
    """A fault from outside (an axis' stream watchdog) for the whole stage -> None."""
    axis_name: str
    reason: str


@dataclass(frozen=True)
class ResetStageFault(Request):
    """One reset for the stage: every axis' controller and driver -> str: the reason the
    stage had ('' if none)."""


@dataclass(frozen=True)
class InjectBackendFaults(Request):
    """Test hook of the soak: faults the backend plays on its next writes and reads (only
    a backend with ``inject``, the sim's) -> str: what was set."""
    write_failures: int = 0
    adc_mode: str = 'normal'
    adc_samples: int = 0


@dataclass(frozen=True)
class BackendFaultsLeft(Request):
    """-> (writes, reads) of the injected faults still to come."""


@dataclass(frozen=True)
class ReadLoadedModules(Request):
    """Which of ``packages`` the loop process has imported (it should carry the loop only:
    no scipy, no python-control, no rclpy) -> tuple of their names."""
    packages: tuple[str, ...] = ('scipy', 'control', 'rclpy', 'matplotlib')


@dataclass(frozen=True)
class LearnerSummary:
    n: int                           # samples per period
    stored_periods: int              # periods the starting table was learned over


@dataclass(frozen=True)
class RunSummary:
    """What the node needs of a trajectory run the loop process queued (the fields of
    ``TrajectoryRun`` it reads)."""
    run_id: int
    start_k: int
    n_samples: int
    learner: LearnerSummary | None = None
    span_m: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class LoopEvent:
    """Base of what the loop process tells the node unasked (carried pickled, in order;
    the node reads them on its executor: ``LoopProcess.poll_events``). ``axis``: the index
    of the axis it is about (0 for one axis)."""
    axis: int = field(default=0, kw_only=True)


@dataclass(frozen=True)
class FaultLatched(LoopEvent):
    source: str                      # whose latch came first: 'driver' or 'compensation'
    reason: str


@dataclass(frozen=True)
class LoopWarning(LoopEvent):
    """A refused setpoint (at most every ``WARN_EVERY_TICKS``), an overload, a request
    the node's stand-in could not carry (added on the node's side)."""
    text: str


@dataclass(frozen=True)
class LearningPeriod(LoopEvent):
    """A learning period finished (``PeriodReport``): to the node's learning topics."""
    report: Any


# ---------------------------------------------------------------- the wire
# What crosses the socket pair, one type per kind of message (never a positional tuple):
# node -> loop process ``Handover`` (first), then ``Call``s; loop process -> node ``Ready`` or
# ``Failed`` (the start), ``Reply``s, ``LoopEvent``s, and ``Stopped`` last.

@dataclass(frozen=True)
class Handover:
    """The loop process's start: per axis its core's and its loop's snapshot, in axis order."""
    cores: tuple[Any, ...]           # DriverCoreState
    loops: tuple[Any, ...]           # ControlLoop snapshots
    options: Any                     # LoopOptions
    axes: tuple[str, ...]


@dataclass(frozen=True)
class Call:
    """A request, pickled apart from its envelope: the loop process reads ``seq`` even when
    it cannot unpickle the request, and refuses it under that number."""
    seq: int
    request: bytes


@dataclass(frozen=True)
class Reply:
    seq: int
    ok: bool                         # False: ``value`` is the exception, raised in the node
    value: Any


@dataclass(frozen=True)
class Ready:
    """The rate fits (``loop_load``): the loop runs."""
    realtime_report: tuple[str, ...]


@dataclass(frozen=True)
class Failed:
    """The loop process did not start, or refused its rate: why."""
    reason: str


@dataclass(frozen=True)
class Stopped:
    """The loop stopped, every axis at its safe voltage: the snapshots to rebuild from."""
    cores: tuple[Any, ...]           # DriverCoreState, the devices closed
    loops: tuple[Any, ...]


@runtime_checkable
class FaultInjecting(Protocol):
    """A backend that plays injected faults (``InjectBackendFaults``)."""

    def inject(self, write_failures: int = 0, adc_mode: str = 'normal',
               adc_samples: int = 0) -> str: ...

    def injected_left(self) -> tuple[int, int]: ...
