"""The fault of a :class:`~.control_loop.ControlLoop`: its chain's latch, seen from the loop.

The chain holds the latch (``piezo_common.fault_latch``): its own, or a stage's that every
axis' controller and driver core share. The loop adds what a fault means to it: one more
in its counters when any part latches, its supervisor re-armed when the latch is reset.
Latching, resetting and reading the reason are the same calls for one axis and a stage.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from piezo_common.fault_latch import FaultLatch

if TYPE_CHECKING:
    from .chain import CompensationChain
    from .step_record import LoopCounters
    from .supervision import LoopSupervisor


class LoopFaults:
    """The fault calls of a loop that has ``chain``, ``counters`` and ``supervisor``."""

    chain: CompensationChain
    counters: LoopCounters
    supervisor: LoopSupervisor

    def latch_fault(self, reason: str) -> bool:
        """Safe state until ``reset_fault``; True if this latched a new fault."""
        return self.chain.latch_fault(reason)

    def reset_fault(self) -> str:
        """Clear the latched fault (the stage's, if it shares one); returns the reason as
        this loop read it ('' if none)."""
        reason = self.chain.fault_reason
        self.chain.reset_fault()           # every part's fault_cleared: the supervisor's too
        return reason

    @property
    def fault(self) -> bool:
        return self.chain.fault

    @property
    def fault_reason(self) -> str:
        return self.chain.fault_reason

    @property
    def latch(self) -> FaultLatch:
        return self.chain.latch

    def use_latch(self, latch: FaultLatch, label: str) -> None:
        """Hold a stage's ``latch`` from now on (the chain's fault is the stage's)."""
        self.chain.use_latch(latch, label)
        latch.join(self, label)

    def fault_latched(self) -> None:
        """Any part latched: counted here (a stage's fault counts on every axis)."""
        self.counters.faults += 1

    def fault_cleared(self) -> None:
        self.supervisor.reset()
