"""The control loop's state as a value: plain frozen data that rebuilds the loop exactly.

Why: the driver's loop process receives the controller at activation and hands it back when
it stops. Moving live objects (by pickling the whole ``ControlLoop``) ties the two processes
to every private attribute of every block; a snapshot names what the next sample depends on
(filter and integrator states, the limiter's last output, the supervisor's counts, the run
and its learner, the stored tables) and nothing else, and ``ControlLoop.from_snapshot``
rebuilds a loop whose next samples equal those of the original to the last bit
(``tests/test_snapshots.py``). What follows from the settings (coefficients, bounds,
derived tables) is recomputed, not carried.

Fields are numbers, strings, tuples and the frozen settings dataclasses (``LoopSettings``,
``TrajectorySpec``, ``LearnedTable``); the learning filter is a tuple of complex numbers.
"""

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class ChainState:
    """``CompensationChain``: the blocks' states and the last sample's outputs."""
    inverse: tuple[float, ...]               # operator outputs of the inverse P-I
    notch: tuple[float, float]
    lead: tuple[float, float]
    lag: tuple[float, float]
    lag_bypassed: bool                       # during a learning run
    pi: tuple[float, float, bool]            # integral, last error, frozen
    limiter: tuple[float, bool, bool, bool]  # last voltage, saturated high / low, slew limited
    outputs: tuple[float, float, float, float, float]   # reference, error, PI, notch, voltage
    position_limited: bool
    fault_reason: str                        # '' : no fault
    fault: bool
    ff_active: bool
    ff_last_m: float
    inverse_clamped: int
    gain_trim: tuple[Any, ...]               # GainTrim.state()
    trimmed_command_m: float


@dataclass(frozen=True)
class LearnerState:
    """``PeriodicLearner``: its construction and where it is in its period and run."""
    run_id: int
    key: str
    reference_m: tuple[float, ...]
    learning_filter: tuple[complex, ...]
    settings: Any                            # LearningSettings
    ff_taps: tuple[float, ...] | None
    position_range_m: tuple[float, float]
    stored_periods: int
    settle_periods: int
    correction_m: tuple[float, ...]          # the table u being played
    ff_table_m: tuple[float, ...] | None
    index: int
    errors_m: tuple[float, ...]              # this period's errors so far
    tainted: str
    due: bool
    desired_m: float
    correction_now_m: float
    period: int
    history: tuple[float, ...]
    best_erms_m: float
    best_correction_m: tuple[float, ...]
    rising: int
    frozen: str
    settle_left: int
    last_learned_erms_m: float
    stored: bool
    drift_m_per_sample: float = 0.0          # the ramp under the repeated period [m/sample]
    base_m: float = 0.0                      # the ramp at this period's first sample
    range_m: float = 0.0                     # what e_rms % is of (0: the period's range)
    fade_from_m: float | None = None         # period 0 faded in from this reference
    observed_ratio: tuple[complex, ...] | None = None   # S / S_lag on the bins
    observing: bool = False                  # playing the first-sight loop (the lag in)
    best_observed: bool = False              # the best period was an observed one
    ff_offset_m: tuple[float, ...] | None = None   # the feedforward's offset per period
    ff_offset_drift_m_per_sample: float = 0.0      # and its ramp (a stage's decoupling)
    ff_base_m: float = 0.0                   # the feedforward's ramp at this period's start


@dataclass(frozen=True)
class RunState:
    """``TrajectoryRun``."""
    run_id: int
    spec: Any                                # TrajectorySpec
    values: tuple[float, ...]
    start_k: int
    ff_m: tuple[float, ...] | None
    n_samples: int
    learner: LearnerState | None


@dataclass(frozen=True)
class LoopSnapshot:
    """``ControlLoop``: everything its next samples depend on."""
    settings: Any                            # LoopSettings in force
    pending_settings: Any                    # LoopSettings requested for the next sample, or None
    lockstep: bool
    chain: ChainState
    supervisor: tuple[int, int, int, float]
    counters: tuple[tuple[str, int], ...]
    setpoint_m: float
    last_k: int
    last_y_m: float
    next_run_id: int
    preview: tuple[tuple[float, ...], int] | None
    run: RunState | None
    pending_run: RunState | None
    ended_learner: LearnerState | None
    tables: tuple[Any, ...]                  # LearnedTable
