"""What the compensation node may ask of the control loop it talks to, as one ``Protocol``.

Why: the node talks to a :class:`~piezo_compensation.core.control_loop.ControlLoop` it
steps itself (lockstep, timer, fast loop in its thread) or, while the driver's loop process
owns the controller, to a stand-in that carries each call there
(``piezo_runtime.loop_standins.RemoteControlLoop``). Both satisfy
:class:`ControlLoopHandle`; mypy checks it (``loop_standins``), so a method added to one and
not the other fails the lint, not a user's run. Stepping (``step``, ``service_learning``) is
not part of it: whoever owns the controller steps it.
"""

from typing import TYPE_CHECKING, Any, Protocol

if TYPE_CHECKING:
    from .control_loop import LoopCounters


class LearnerView(Protocol):
    @property
    def n(self) -> int: ...                      # samples per period

    @property
    def stored_periods(self) -> int: ...         # periods the starting table had learned


class RunView(Protocol):
    """A queued trajectory run as the node reads it (``TrajectoryRun``, ``RunSummary``)."""

    @property
    def run_id(self) -> int: ...

    @property
    def start_k(self) -> int: ...

    @property
    def n_samples(self) -> int: ...

    @property
    def learner(self) -> LearnerView | None: ...

    @property
    def span_m(self) -> tuple[float, float]: ...


class TablesHandle(Protocol):
    def save(self, path: str) -> int: ...

    def load(self, path: str, rate_hz: float) -> int: ...


class FaultOwner(Protocol):
    """A latched fault with its reason (the controller's and the driver core's)."""

    @property
    def fault(self) -> bool: ...

    @property
    def fault_reason(self) -> str: ...

    def latch_fault(self, reason: str) -> bool: ...

    def reset_fault(self) -> str: ...


class ControlLoopHandle(FaultOwner, Protocol):
    @property
    def rate_hz(self) -> float: ...

    @property
    def ts(self) -> float: ...

    @property
    def lockstep(self) -> bool: ...

    @property
    def counters(self) -> 'LoopCounters': ...

    @property
    def gain_trim(self) -> float: ...            # NaN while the trim is off

    @property
    def learning_store(self) -> TablesHandle: ...

    def request(self, settings: Any) -> None: ...

    def set_setpoint(self, position_m: float, age_s: float = 0.0) -> str: ...

    def start_trajectory(self, spec: Any, learn: bool = False,
                         periods: int = 0) -> RunView: ...

    def stop_trajectory(self) -> None: ...
