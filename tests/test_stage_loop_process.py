"""A stage of several axes in one loop process (``LoopProcess`` with N cores and loops),
without ROS: every axis stepped on one sample index, a stage setpoint never taken torn, a
stage run started on one sample on every axis, one fault for the stage named by its axis
and one reset, every axis handed back at its safe voltage, the channels of one simulated
stage still sharing their plant after the round trip. No timing is asserted
(benchmarks/bench_hardware_rate.py --axes measures the rate)."""

import dataclasses

import numpy as np

from driver_util import wait_for
from piezo_compensation.core.control_loop import ControlLoop
from piezo_compensation.core.parameters import default_values, settings_from_values
from piezo_compensation.core.stage_loop import StageLoop, StageRun
from piezo_runtime.loop_process import LoopOptions, LoopProcess
from piezo_runtime.loop_requests import (
    FaultLatched,
    InjectBackendFaults,
    LatchStageFault,
    ResetStageFault,
    StartStageRun,
)
from piezo_runtime.loop_standins import RemoteControlLoop, RemoteDriverCore
from piezo_sim.plant import PlantParams
from piezo_sim.stage_backend import SimStage
from piezo_sim.stage_plant import StageParams
from piezo_stage_driver.driver_core import DriverConfig, DriverCore

RATE = 5000.0
AXES = ('x', 'y')


def _stage():
    """Two axes, the channels of one simulated coupled stage, and their loops."""
    plants = tuple(dataclasses.replace(PlantParams(seed=i + 1), rate_hz=RATE) for i in range(2))
    c = ((0.0, 0.02), (0.015, 0.0))
    sim = SimStage(StageParams(AXES, plants, c, ((0.0, 0.0), (0.0, 0.0))))
    cores = []
    for a in AXES:
        core = DriverCore(DriverConfig(rate_hz=RATE, watchdog_timeout_s=1.0), sim.channel(a))
        core.configure()
        core.activate()
        cores.append(core)
    v = default_values()
    v.update({'rate_hz': RATE, 'notch.f0_hz': 0.4 * RATE, 'lockstep': False})
    loops = [ControlLoop(settings_from_values(v), lockstep=False) for _ in AXES]
    return cores, loops


def _wait(pred, timeout_s=10.0):
    return wait_for(pred, timeout_s, every_s=0.02)


def test_a_stage_in_one_loop_process():
    cores, loops = _stage()
    proc = LoopProcess(cores, loops, LoopOptions(RATE, priority=0, ring_size=1 << 15),
                       axes=AXES)
    remote_cores = [RemoteDriverCore(proc, c, i) for i, c in enumerate(cores)]
    remote_loops = [RemoteControlLoop(proc, lp, i) for i, lp in enumerate(loops)]
    try:
        # the stage setpoint: both axes move, each to its own position
        proc.set_stage_setpoint([30e-6, 20e-6])
        assert _wait(lambda: remote_cores[0].voltage_v > 25.0 and
                     remote_cores[1].voltage_v > 15.0), \
            [c.voltage_v for c in remote_cores]
        assert remote_cores[0].voltage_v > remote_cores[1].voltage_v
        # alternating vectors written as fast as this process can: no sample of the rings
        # holds x of one and y of the other
        vectors = ([20e-6, 40e-6], [30e-6, 25e-6])
        start = min(r.written for r in proc.rings)
        for i in range(20000):
            proc.set_stage_setpoint(vectors[i & 1])
        assert _wait(lambda: min(r.written for r in proc.rings) > start + 200)
        end = min(r.written for r in proc.rings)
        refs = [np.asarray(r.read(start, end - start)[2]['reference_m']) for r in proc.rings]
        pairs = {(round(x * 1e9), round(y * 1e9)) for x, y in zip(*refs)}
        assert pairs <= {(30000, 20000), (20000, 40000), (30000, 25000)}, pairs
        # a stage run: every axis on the same first sample (the plan made against the
        # stand-ins' settings, as the stage node makes it)
        planner = StageLoop(AXES, remote_loops)
        t = np.linspace(0.0, 1.0, 500)
        run = StageRun({'x': 30e-6 + 5e-6 * np.sin(2 * np.pi * 10 * t),
                        'y': 20e-6 + 5e-6 * np.cos(2 * np.pi * 10 * t)})
        prepared, lead = planner.prepare(run)
        first = proc.call(StartStageRun(run, prepared, lead), timeout_s=10.0)
        assert _wait(lambda: min(r.written for r in proc.rings) > first + 10)
        ids = [np.asarray(r.read(first - 5, 10)[2]['run_id']) for r in proc.rings]
        assert ids[0].tolist() == ids[1].tolist() and ids[0][5] > 0 and ids[0][4] != ids[0][5]
        # a DAC of y that fails: the stage's one fault, named by y, every axis safe
        assert proc.call(InjectBackendFaults(write_failures=20, axis=1))
        assert _wait(lambda: all(c.fault for c in remote_cores) and
                     all(lp.fault for lp in remote_loops))
        assert remote_cores[0].fault_reason.startswith('axis y: driver: '), \
            remote_cores[0].fault_reason
        assert _wait(lambda: all(abs(c.voltage_v) < 1e-9 for c in remote_cores))
        latched = [ev for ev in proc.poll_events() if isinstance(ev, FaultLatched)]
        assert {ev.axis for ev in latched} == {0, 1}, latched
        reason = proc.call(ResetStageFault())
        assert reason.startswith('axis y: '), reason
        assert _wait(lambda: not any(c.fault for c in remote_cores) and
                     not any(lp.fault for lp in remote_loops))
        # a fault from outside (x's watchdog) for the whole stage
        proc.call(LatchStageFault('x', 'displacement stream stopped'))
        assert _wait(lambda: remote_cores[1].fault and remote_loops[1].fault)
        # one latch for both axes and their drivers: y's parts read the stage's reason,
        # naming the axis and the part that latched it
        assert remote_loops[1].fault_reason == \
            'axis x: compensation: displacement stream stopped'
        assert remote_cores[1].fault_reason == remote_loops[1].fault_reason
        assert remote_loops[0].fault_reason == 'displacement stream stopped'
        assert proc.call(ResetStageFault()) == \
            'axis x: compensation: displacement stream stopped'
        proc.set_stage_setpoint([25e-6, 25e-6])
        assert _wait(lambda: all(c.voltage_v > 15.0 for c in remote_cores))
    finally:
        back = proc.stop()
    assert back is not None and proc.returned_axes is not None
    (cx, lx), (cy, ly) = proc.returned_axes
    assert abs(cx.voltage_v) < 1e-9 and abs(cy.voltage_v) < 1e-9   # every axis ramped
    assert lx.counters.samples == ly.counters.samples > 1000
    # the channels came back sharing one plant, which moved in the loop process once a tick
    assert cx.backend.stage is cy.backend.stage
    assert cx.backend.stage.moves >= lx.counters.samples
