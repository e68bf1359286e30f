"""The lockstep experiment without ROS: the same objects, in the same order as the graph.

Graph order (lockstep timing, docs/design.md): y_0 = plant.step(the DAC's initial 0 V); for
each k the control loop computes v_k from y_k, and y_{k+1} = plant.step(v_k), so a command
acts one sample after the measurement it was computed from. Tests check that the graph's
``controller_state`` equals this to 1e-9.
"""

from dataclasses import dataclass

import numpy as np

from piezo_compensation.core.control_loop import ControlLoop, TrajectorySpec
from piezo_compensation.core.learning import PeriodReport

from .plant import PiezoStagePlant


@dataclass
class OfflineRecord:
    """Per-sample columns of one offline run (the fields of ``controller_state``)."""

    sample_index: np.ndarray
    reference_m: np.ndarray
    measured_m: np.ndarray
    voltage_v: np.ndarray
    true_position_m: np.ndarray
    fault: np.ndarray


class OfflineStage:
    """A plant and a control loop stepped in the graph's order, sample by sample."""

    def __init__(self, plant: PiezoStagePlant, loop: ControlLoop, initial_v: float = 0.0):
        self.plant, self.loop = plant, loop
        self.k = 0
        self._y = plant.step(initial_v)
        self.learning_reports: list[PeriodReport] = []   # one per learning period finished

    def run(self, n: int) -> OfflineRecord:
        """Step ``n`` samples; the columns of what the loop published."""
        cols = [np.empty(n) for _ in range(5)]
        fault = np.zeros(n, bool)
        idx, ref, meas, volt, true = cols
        loop, plant = self.loop, self.plant
        for i in range(n):
            out = self._y
            rec = loop.step(self.k, out.position_m, out.adc_saturated)
            idx[i], ref[i], meas[i], volt[i] = self.k, rec.reference_m, rec.measured_m, \
                rec.voltage_v
            fault[i] = rec.fault
            true[i] = plant.true_position_m
            self._y = plant.step(rec.voltage_v)
            self.k += 1
            report = loop.service_learning()       # between samples, as the node does
            if report is not None:
                self.learning_reports.append(report)
        return OfflineRecord(idx.astype(np.int64), ref, meas, volt, true, fault)

    def run_trajectory(self, spec: TrajectorySpec, learn: bool = False, periods: int = 0
                       ) -> OfflineRecord:
        """Start ``spec`` at the next sample and run exactly its samples (``learn``:
        ``periods`` learning periods, see ``ControlLoop.start_trajectory``)."""
        run = self.loop.start_trajectory(spec, learn, periods)
        rec = self.run(run.n_samples)
        self.loop.service_learning()             # the run's end: its table is stored
        return rec


def run_closed_loop(plant: PiezoStagePlant, loop: ControlLoop, references_m=None,
                    voltages_v=None, initial_v: float = 0.0) -> OfflineRecord:
    """A table run from a fresh start: ``references_m`` closed loop (or open loop, as the
    loop's settings say), ``voltages_v`` an open-loop voltage table."""
    table = voltages_v if voltages_v is not None else references_m
    spec = TrajectorySpec('table', samples=tuple(float(x) for x in table),
                          open_loop_voltage=voltages_v is not None)
    return OfflineStage(plant, loop, initial_v).run_trajectory(spec)
