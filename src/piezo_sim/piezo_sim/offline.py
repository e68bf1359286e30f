"""The lockstep experiment without ROS: the same objects, in the same order as the graph.

Graph order (lockstep timing, docs/design.md): y_0 = plant.step(the DAC's initial 0 V); for
each k the control loop computes v_k from y_k, and y_{k+1} = plant.step(v_k), so a command
acts one sample after the measurement it was computed from. Tests check that the graph's
``controller_state`` equals this to 1e-9.
"""

from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np

from piezo_compensation.core.control_loop import ControlLoop, TrajectorySpec
from piezo_compensation.core.learning import PeriodReport
from piezo_compensation.core.stage_loop import StageLoop, StageRun

from .plant import PiezoStagePlant
from .stage_plant import StagePlant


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
            if rec is None:
                raise RuntimeError('a sample stepped twice offline')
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


def run_closed_loop(plant: PiezoStagePlant, loop: ControlLoop,
                    references_m: Sequence[float] | np.ndarray | None = None,
                    voltages_v: Sequence[float] | np.ndarray | None = None,
                    initial_v: float = 0.0) -> OfflineRecord:
    """A table run from a fresh start: ``references_m`` closed loop (or open loop, as the
    loop's settings say), ``voltages_v`` an open-loop voltage table."""
    table = voltages_v if voltages_v is not None else references_m
    if table is None:
        raise ValueError('run_closed_loop needs references_m or voltages_v')
    spec = TrajectorySpec('table', samples=tuple(float(x) for x in table),
                          open_loop_voltage=voltages_v is not None)
    return OfflineStage(plant, loop, initial_v).run_trajectory(spec)


class OfflineStageOfAxes:
    """A stage of several axes (``StagePlant``) and its ``StageLoop`` stepped in the graph's
    order: every axis' sample k measured, every axis' loop stepped on k, every command
    applied from k + 1."""

    def __init__(self, plant: StagePlant, stage: StageLoop,
                 initial_v: Sequence[float] | None = None) -> None:
        if plant.axes != stage.axes:
            raise ValueError(f'plant axes {plant.axes} != controller axes {stage.axes}')
        self.plant, self.stage = plant, stage
        self.k = 0
        self._y = plant.step(list(initial_v) if initial_v is not None
                             else [0.0] * len(plant.axes))
        self.learning_reports: dict[str, list[PeriodReport]] = {a: [] for a in plant.axes}

    def run(self, n: int) -> dict[str, OfflineRecord]:
        """Step ``n`` samples; per axis the columns of what its loop published."""
        axes = self.plant.axes
        m = len(axes)
        cols = [[np.empty(n) for _ in range(5)] for _ in range(m)]
        fault = [np.zeros(n, bool) for _ in range(m)]
        stage, plant = self.stage, self.plant
        volts = [0.0] * m
        for i in range(n):
            outs = self._y
            recs = stage.step(self.k, [o.position_m for o in outs],
                              [o.adc_saturated for o in outs])
            true = plant.true_positions_m
            for a, rec in enumerate(recs):
                if rec is None:
                    raise RuntimeError('a sample stepped twice offline')
                idx, ref, meas, volt, tru = cols[a]
                idx[i], ref[i], meas[i], volt[i], tru[i] = \
                    self.k, rec.reference_m, rec.measured_m, rec.voltage_v, true[a]
                fault[a][i] = rec.fault
                volts[a] = rec.voltage_v
            self._y = plant.step(volts)
            self.k += 1
            for axis, loop in zip(axes, stage.loops):
                report = loop.service_learning()
                if report is not None:
                    self.learning_reports[axis].append(report)
        return {a: OfflineRecord(c[0].astype(np.int64), c[1], c[2], c[3], c[4], fault[j])
                for j, (a, c) in enumerate(zip(axes, cols))}

    def run_stage(self, run: StageRun) -> dict[str, OfflineRecord]:
        """Start ``run`` on every axis, step its lead-in and its samples; the records of its
        samples (the lead-in left out)."""
        first = self.stage.start(run)
        lead = first - self.k
        n = len(next(iter(run.tables.values())))
        recs = self.run(lead + n)
        for loop in self.stage.loops:
            loop.service_learning()
        return {a: OfflineRecord(*(getattr(r, f.name)[lead:] for f in fields(r)))
                for a, r in recs.items()}
