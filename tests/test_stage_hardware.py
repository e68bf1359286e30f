"""A two-axis stage on the hardware path as a user runs it: ``run_hardware --axes x,y`` (one
lifecycle driver per axis, one fast loop stepping both on one tick, the simulated coupled
stage as the backend) in a process of its own, ``stage_scan`` as another process, the bag it
wrote read back."""

import subprocess
import threading

import numpy as np
import pytest

from conftest import installed_executable
from graph_util import stop_process
from piezo_compensation.tools.bag_io import read_topic


@pytest.fixture
def xy_hardware():
    p = subprocess.Popen([installed_executable('piezo_bringup', 'run_hardware'), '--axes', 'x,y',
                          '-p', 'backend:=sim'],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(p.stdout), daemon=True)
    reader.start()
    yield p, lines
    stop_process(p, timeout_s=20.0)
    reader.join(10)


def _run(exe, *args, timeout_s=120):
    r = subprocess.run([installed_executable('piezo_bringup', exe), *args],
                       capture_output=True, text=True, timeout=timeout_s)
    return r.returncode, r.stdout + r.stderr


def test_a_raster_on_the_hardware_stage_starts_both_axes_on_one_sample(xy_hardware, tmp_path):
    p, lines = xy_hardware
    bag = tmp_path / 'scan'
    code, text = _run('stage_scan', 'raster', '--fast', 'x', '--slow', 'y', '--span-um', '10',
                      '10', '--lines', '4', '--line-rate-hz', '50', '--out', str(bag))
    assert code == 0, text[-3000:] + ''.join(lines[-30:])
    assert 'raster on x, y: 800 samples from' in text and 'on every axis' in text, text
    assert 'axis x: e_rms' in text and 'axis y: e_rms' in text, text
    b = read_topic(bag, 'state_batch', ['first_sample_index', 'samples_per_axis', 'run_id',
                                        'axes'])
    # every axis' samples on one index: each message holds both axes' same samples, and
    # the scan's run id appears on both from the same sample
    firsts = {}
    for first, n, run_id, axes in zip(b['first_sample_index'], b['samples_per_axis'],
                                      b['run_id'], b['axes']):
        assert list(axes) == ['x', 'y']
        ids = np.asarray(run_id).reshape(2, int(n))
        for a in range(2):
            changed = np.flatnonzero(ids[a] == ids[a].max())
            if a not in firsts and ids[a].max() > 0 and len(changed):
                firsts[a] = int(first) + int(changed[0])
    assert len(firsts) == 2 and firsts[0] == firsts[1], firsts
    # bad input: refused with the reason, nothing started
    code, text = _run('stage_scan', 'raster', '--fast', 'x', '--slow', 'q', '--span-um', '10',
                      '10', '--lines', '4', '--line-rate-hz', '50')
    assert code == 1 and "unknown axis 'q'" in text, text[-3000:]
    assert p.poll() is None, ''.join(lines[-30:])
    assert stop_process(p, timeout_s=20.0) == 0
    said = ''.join(lines)
    assert 'stage loop at 10000 Hz for axes x, y' in said, said[-3000:]
    for axis in ('x', 'y'):
        assert f'[stage.{axis}.driver]: exit (signal 2): safe voltage 0.000 V written' in said, \
            said[-3000:]
    # at exit the log says so, not that the stage waits for an axis to come back
    assert 'exits) after' in said and 'resume when every axis' not in said, said[-3000:]


@pytest.mark.parametrize('in_process', [True, False], ids=['loop_process', 'thread'])
def test_one_fault_for_the_hardware_stage_named_by_its_axis_and_one_reset(tmp_path, in_process):
    """A DAC of y that fails: every axis' driver and controller latch, both DACs ramp to
    their safe voltage, the stage's reason names y; one reset (x's node) clears the stage.
    One driver deactivated stops the stage with every axis safe; activated, it resumes.
    The same in the loop process (hardware.yaml) and in a thread of the node's process."""
    import time

    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from piezo_bringup.run_graph import installed_config, ros_args
    from piezo_bringup.run_hardware import (
        SimStageBackends,
        activate_stage,
        make_stage_hardware_nodes,
    )
    from piezo_stage_driver.driver_node import write_safe_voltage_at_exit

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    from piezo_runtime.loop_requests import InjectBackendFaults
    args = ros_args([installed_config('hardware.yaml')], '/hwfault', use_sim_time=False,
                    extra=['-p', 'backend:=sim', '-p',
                           f'fast_loop.process:={str(in_process).lower()}'])
    nodes = make_stage_hardware_nodes(['x', 'y'], args, '/hwfault', SimStageBackends(['x', 'y']),
                                      context=ctx)
    stage, drivers = nodes[0], nodes[-2:]
    ex = SingleThreadedExecutor(context=ctx)

    def wait(condition, what, timeout_s=10.0):
        deadline = time.monotonic() + timeout_s
        while not condition():
            assert time.monotonic() < deadline, f'no {what} in {timeout_s} s'
            ex.spin_once(timeout_sec=0.01)
    try:
        activate_stage(drivers, nodes)
        for n in nodes:
            ex.add_node(n)
        wait(lambda: stage.runner.running, 'stage loop')
        assert (stage.runner.proc is not None) == in_process
        assert drivers[0].get_parameter('fast_loop.process').value == in_process
        stage.runner.set_setpoint_vector([30e-6, 20e-6])
        wait(lambda: all(d.core.voltage_v > 20.0 for d in drivers), 'move to the setpoint')
        if in_process:
            assert stage.runner.proc.call(InjectBackendFaults(write_failures=20, axis=1))
        else:
            stage.runner.place.call(lambda: drivers[1].core.backend.inject(write_failures=20))
        loops = [n.loop for n in stage.axis_nodes]
        wait(lambda: all(d.core.fault for d in drivers) and
             all(lp.fault for lp in loops), 'fault on every owner')
        # the loop process reports its faults as events, read by the batch timer
        wait(lambda: stage.stage_fault_reason().startswith('axis y: '), 'the reason')
        assert stage.stage_fault_reason().startswith('axis y: '), stage.stage_fault_reason()
        assert drivers[0].core.fault_reason.startswith('axis y: driver: '), \
            drivers[0].core.fault_reason
        wait(lambda: all(abs(d.core.voltage_v) < 1e-9 for d in drivers), 'safe voltage')
        reason = stage.axis_nodes[0].on_reset()          # x's ~/reset_fault: the stage's
        assert reason.startswith('axis y: '), reason
        wait(lambda: not any(d.core.fault for d in drivers) and
             not any(lp.fault for lp in loops), 'every owner reset')
        wait(lambda: all(d.core.voltage_v > 20.0 for d in drivers), 'back at the setpoint')
        # x deactivated: the stage stops, y ramps to its safe voltage too; x active again:
        # the stage resumes at its setpoint
        drivers[0].trigger_deactivate()
        assert not stage.runner.running
        assert all(abs(d.core.voltage_v) < 1e-9 for d in drivers), \
            [d.core.voltage_v for d in drivers]
        drivers[0].trigger_activate()
        wait(lambda: stage.runner.running, 'stage loop again')
        wait(lambda: all(d.core.voltage_v > 20.0 for d in drivers), 'the setpoint again')
    finally:
        for d in drivers:
            write_safe_voltage_at_exit(d, [])
        for n in nodes:
            n.destroy_node()
        ex.shutdown()
        rclpy.try_shutdown(context=ctx)
