"""What one step of the loop did, and what the loop counted: plain slotted objects, reused
every sample (the per-sample path fills fields, it allocates nothing)."""

from typing import Any

from piezo_common.flags import FAULT, OPEN_LOOP, POSITION_LIMITED, SLEW_LIMITED, VOLTAGE_SATURATED


class StepRecord:
    """What one step did (the fields of ``ControllerState``); reused every sample."""

    __slots__ = ('sample_index', 'run_id', 'reference_m', 'measured_m', 'error_m',
                 'pi_output_m', 'notch_output_m', 'voltage_v', 'open_loop',
                 'voltage_saturated', 'slew_limited', 'position_limited', 'fault',
                 'fault_reason', 'new_fault', 'learned_m')

    def __init__(self) -> None:
        self.sample_index = self.run_id = 0
        self.reference_m = self.measured_m = self.error_m = 0.0
        self.pi_output_m = self.notch_output_m = self.voltage_v = self.learned_m = 0.0
        self.open_loop = self.voltage_saturated = self.slew_limited = False
        self.position_limited = self.fault = self.new_fault = False
        self.fault_reason = ''

    def fill(self, chain: Any, v: float, run: Any, measured_m: float) -> None:
        """This sample's fields from the chain after its step (``CompensationChain``), the
        voltage ``v`` written, the ``TrajectoryRun`` played (or None) and the measurement
        the step used. A learning run records the user's reference, and the correction it
        added to it apart (``learned_m``)."""
        lim = chain.limiter
        self.run_id = run.run_id if run is not None else 0
        lr = run.learner if run is not None else None
        if lr is None:
            self.reference_m = chain.reference_m
            self.error_m = chain.error_m
            self.learned_m = 0.0
        else:
            self.reference_m = lr.desired_m
            self.error_m = lr.desired_m - measured_m
            self.learned_m = lr.correction_m
        self.pi_output_m = chain.pi_output_m
        self.notch_output_m = chain.notch_output_m
        self.voltage_v = v
        self.open_loop = run is not None and run.open_loop
        self.voltage_saturated = lim.saturated_high or lim.saturated_low
        self.slew_limited = lim.slew_limited
        self.position_limited = chain.position_limited
        latch = chain.latch                # the stage's fault as the chain reads it
        reason = latch.reason
        self.fault = reason != ''
        self.fault_reason = reason if not reason or latch.origin is chain else \
            latch.stage_reason

    def flags(self) -> int:
        """The booleans as ``FLAG_BITS`` (what a batch message carries per sample)."""
        return ((OPEN_LOOP if self.open_loop else 0)
                | (VOLTAGE_SATURATED if self.voltage_saturated else 0)
                | (SLEW_LIMITED if self.slew_limited else 0)
                | (POSITION_LIMITED if self.position_limited else 0)
                | (FAULT if self.fault else 0))


class LoopCounters:
    """Counters for ``/diagnostics``; plain ints, O(1) per sample."""

    __slots__ = ('samples', 'missed_samples', 'duplicate_samples', 'rejected_setpoints',
                 'rejected_samples', 'saturated_samples', 'slew_limited_samples',
                 'position_limited_samples', 'faults')

    def __init__(self) -> None:
        self.samples = self.missed_samples = self.duplicate_samples = 0
        self.rejected_setpoints = self.rejected_samples = self.saturated_samples = 0
        self.slew_limited_samples = self.position_limited_samples = self.faults = 0

    def count_limits(self, chain: Any) -> None:
        """The limits the chain's step hit (``CompensationChain``)."""
        lim = chain.limiter
        if lim.saturated_high or lim.saturated_low:
            self.saturated_samples += 1
        if lim.slew_limited:
            self.slew_limited_samples += 1
        if chain.position_limited:
            self.position_limited_samples += 1

    def as_dict(self) -> dict[str, int]:
        return {name: getattr(self, name) for name in self.__slots__}
