"""The fast loop in a process of its own (``loop_process``), without ROS: the state handed
over and back, requests and refusals across the process boundary, events, and the safe
voltage whatever ends the loop process (stop, SIGTERM, its parent killed). No timing is
asserted: benchmarks/bench_hardware_rate.py measures it."""

import os
import signal
import subprocess
import sys
import textwrap
from dataclasses import dataclass

import numpy as np
import pytest

from driver_util import check_invariants, make_iio_tree, read_code, wait_for
from piezo_compensation.core.control_loop import ControlLoop, TrajectorySpec
from piezo_compensation.core.parameters import default_values, settings_from_values
from piezo_runtime.loop_process import LoopOptions, LoopProcess
from piezo_runtime.loop_requests import (
    FaultLatched,
    InjectBackendFaults,
    LoopProcessError,
    LoopWarning,
    ReadFaultReason,
    ReadLoadedModules,
    ReadSettings,
    Request,
    RunSummary,
)
from piezo_runtime.loop_standins import RemoteControlLoop, RemoteDriverCore
from piezo_stage_driver.backends.fake import FakeBackend
from piezo_stage_driver.backends.iio import IioBackend
from piezo_stage_driver.driver_core import DriverConfig, DriverCore

RATE = 5000.0


def _values(**extra):
    v = default_values()
    v.update({'rate_hz': RATE, 'notch.f0_hz': 0.4 * RATE, 'lockstep': False})
    v.update(extra)
    return v


def _start(backend=None, **extra):
    core = DriverCore(DriverConfig(rate_hz=RATE, watchdog_timeout_s=1.0),
                      backend or FakeBackend(log_limit=None))
    core.configure()
    core.activate()
    loop = ControlLoop(settings_from_values(_values(**extra)), lockstep=False)
    proc = LoopProcess(core, loop, LoopOptions(RATE, priority=0, ring_size=1 << 15))
    return proc, RemoteDriverCore(proc, core), RemoteControlLoop(proc, loop)


def _wait(pred, timeout_s=5.0):
    return wait_for(pred, timeout_s, every_s=0.02)


def _ended(pid):
    """Gone, or a zombie nobody reaps (PID 1 of a container may not)."""
    try:
        with open(f'/proc/{pid}/stat') as f:
            return f.read().rsplit(')', 1)[1].split()[0] == 'Z'
    except FileNotFoundError:
        return True


def test_the_state_goes_over_and_comes_back_with_every_sample_and_write():
    proc, core, loop = _start()
    try:
        loop.set_setpoint(20e-6)
        assert _wait(lambda: core.n.samples > 2000)
        ki = proc.call(ReadSettings()).chain.ki
        loop.request(settings_from_values(_values(**{'pi.ki': 2 * ki})))
        assert _wait(lambda: loop.counters.samples > 4000)
        assert core.voltage_v > 1.0 and not core.fault and not loop.fault
    finally:
        back = proc.stop()
    assert back is not None, 'the loop process handed its state back'
    real_core, real_loop = back
    assert real_loop.settings.chain.ki == pytest.approx(2 * ki), 'the request was taken'
    assert real_loop.setpoint_m == 20e-6
    n = real_loop.counters.samples
    assert n == real_core.n.samples > 4000 and real_loop.last_k == n - 1
    # every sample in the ring, in order, the stage at the setpoint through the loopback
    first, lost, cols = proc.ring.read(max(0, proc.ring.written - 30000), 30000)
    assert lost == 0 and len(cols['t_s']) == proc.ring.written - first
    assert np.all(np.diff(cols['t_s']) > 0)
    assert cols['position_m'][-200] == pytest.approx(20e-6, rel=0.05)
    # the device ramped to the safe voltage before it was closed and handed back
    fake = real_core.backend
    assert not fake.is_open and fake.held_dac_v == 0.0 and real_core.voltage_v == 0.0
    # every write the loop process made, within limits and slew
    assert check_invariants(fake.log, rate_hz=RATE) == real_core.n.writes


def test_refusals_and_answers_cross_the_process_boundary():
    proc, core, loop = _start()
    try:
        loop.set_setpoint(40e-6)
        assert _wait(lambda: core.voltage_v > 30.0)
        # limits that exclude the present output: refused there, raised here, with why
        with pytest.raises(ValueError, match='exclude the present output'):
            loop.request(settings_from_values(_values(**{'limits.voltage_max_v': 5.0})))
        loop.set_setpoint(float('nan'))           # one-way: the refusal comes as an event
        assert _wait(lambda: any('rejected' in e.text for e in proc.poll_events()
                                 if isinstance(e, LoopWarning)))
        run = loop.start_trajectory(TrajectorySpec(kind='sine', duration_s=0.2,
                                                   amplitude=5e-6, offset=30e-6,
                                                   frequency_hz=10.0))
        assert run.run_id >= 1 and run.n_samples == int(0.2 * RATE) and run.learner is None
        assert run.start_k > 0
        assert loop.latch_fault('test fault') is True
        assert _wait(lambda: core.voltage_v == 0.0 and loop.fault)
        assert loop.fault_reason == 'test fault'
        assert FaultLatched('compensation', 'test fault') in proc.poll_events()
        st = proc.read_status()
        assert st.loop_fault and st.driver_fault and st.voltage_v == 0.0 and st.k > 0
        assert loop.reset_fault() == 'test fault'
        assert _wait(lambda: not loop.fault), 'the status block follows within a few ticks'
    finally:
        proc.stop()


def test_a_setpoint_flood_costs_the_loop_nothing_and_the_latest_wins():
    """100 000 setpoints as fast as the node can write them (far above the loop's rate):
    written to shared memory, not sent, so nothing queues; the last one is the reference."""
    proc, core, loop = _start()
    try:
        assert _wait(lambda: core.n.samples > 1000)
        k0 = proc.k
        for i in range(100_000):
            loop.set_setpoint(10e-6 + 20e-6 * (i % 2))
        loop.set_setpoint(35e-6)
        assert _wait(lambda: proc.ring.read(proc.ring.written - 1, 1)[2]['reference_m'][0]
                     == 35e-6)
        assert loop.counters.rejected_setpoints == 0 and proc.k > k0
    finally:
        back = proc.stop()
    assert back[1].setpoint_m == 35e-6


def test_a_request_larger_than_the_socket_buffer_is_answered():
    """A sampled trajectory of 400 000 points (3.2 MB pickled; identify_stage sends such
    waveforms) once blocked the node in send() while the loop waited for the doorbell."""
    proc, core, loop = _start()
    try:
        volts = tuple(float(v) for v in 10.0 + 5.0 * np.sin(np.arange(400_000) * 1e-3))
        run = loop.start_trajectory(TrajectorySpec(kind='table', samples=volts,
                                                   duration_s=len(volts) / RATE,
                                                   open_loop_voltage=True))
        assert run.n_samples == len(volts)
        assert _wait(lambda: core.voltage_v > 9.0), 'the open-loop run drives the output'
    finally:
        assert proc.stop() is not None


def test_a_learning_run_reports_its_periods_from_the_loop_process():
    proc, core, loop = _start(**{'learning.cutoff_hz': 250.0})
    try:
        loop.set_setpoint(30e-6)
        assert _wait(lambda: core.n.samples > 2000)
        run = loop.start_trajectory(TrajectorySpec(kind='sine', amplitude=10e-6, offset=30e-6,
                                                   frequency_hz=50.0), True, 5)
        assert run.learner is not None and run.learner.n == int(RATE / 50.0)
        assert run.n_samples == 5 * run.learner.n
        # the reports arrive as events (read by poll_events, as the node's timer does)
        assert _wait(lambda: proc.poll_events() is not None and len(proc.learning_reports) >= 5)
        assert _wait(lambda: loop.counters.samples > run.start_k + run.n_samples)
    finally:
        back = proc.stop()
    assert [r.period for r in proc.learning_reports][:5] == [0, 1, 2, 3, 4]
    assert all(r.run_id == run.run_id for r in proc.learning_reports)
    # the table learned there comes back with the control loop
    spec = TrajectorySpec(kind='sine', amplitude=10e-6, offset=30e-6, frequency_hz=50.0)
    table = back[1].learning_store.get(spec.period_key(RATE))
    assert table is not None and len(table.correction_m) == run.learner.n


@dataclass(frozen=True)
class _NotARequest(Request):
    """A request type defined here: the loop process cannot even import it."""
    value: int = 1


def test_a_request_the_loop_process_does_not_know_is_refused_by_name():
    proc, core, loop = _start()
    try:
        with pytest.raises(LoopProcessError, match=r"does not handle 'RunSummary'.*"
                           r"LatchFault.*StartTrajectory"):
            proc.call(RunSummary(1, 2, 3))
        with pytest.raises(LoopProcessError, match='could not read the request.*test_loop'):
            proc.call(_NotARequest())
        with pytest.raises(LoopProcessError, match='FakeBackend plays no injected faults'):
            proc.call(InjectBackendFaults(write_failures=1))
        # refused, not broken: the next request is answered and the loop ran on
        k = proc.k
        assert proc.call(ReadFaultReason('controller')) == ''
        assert _wait(lambda: proc.k > k + 100), f'the loop stopped at tick {proc.k}'
    finally:
        proc.stop()


@pytest.mark.parametrize('backend', ['fake', 'sim'])
def test_the_loop_process_carries_the_loop_only_no_scipy_nor_python_control(backend):
    """Settings changed (notch, lead, lag, limits rebuilt there), a trajectory and a learning
    run started (prepared in this process) and a table saved, on the fake backend and on the
    simulated stage (its plant rebuilt there from its parameters and state): the loop
    process has still imported neither scipy nor python-control (seconds and ~100 MB each;
    an import between two ticks would stall the loop)."""
    from piezo_sim.driver_backend import SimBackend
    lead = {'lead.enabled': True, 'lead.zero_hz': 800.0, 'lead.pole_hz': 1600.0,
            'lag.enabled': True, 'lag.zero_hz': 20.0, 'lag.pole_hz': 1.0}
    proc, core, loop = _start(SimBackend(RATE) if backend == 'sim' else None, **lead)
    try:
        loop.set_setpoint(30e-6)
        assert _wait(lambda: core.n.samples > 1000)
        loop.request(settings_from_values(_values(**lead, **{'pi.kp': 0.2,
                                                             'notch.f0_hz': 1500.0})))
        loop.start_trajectory(TrajectorySpec(kind='noise', amplitude=1e-6, offset=30e-6,
                                             frequency_hz=500.0, duration_s=0.2))
        run = loop.start_trajectory(TrajectorySpec(kind='sine', amplitude=5e-6, offset=30e-6,
                                                   frequency_hz=50.0), True, 3)
        assert _wait(lambda: loop.counters.samples > run.start_k + run.n_samples), \
            f'the learning run did not end: {loop.counters.samples} samples'
        loaded = proc.call(ReadLoadedModules())
    finally:
        proc.stop()
    assert loaded == (), f'the loop process imported {loaded}'


def test_a_stopped_loop_process_is_freed_without_waiting_for_the_garbage_collector():
    """Its mapping (the ring: megabytes, every page touched) goes when the last reference
    does. A reference cycle kept each one until a full collection: +6 MB a minute in the
    hardware soak, which starts a new loop process every minute."""
    import gc
    import weakref
    gc.disable()
    try:
        proc, core, loop = _start()
        loop.set_setpoint(20e-6)
        assert _wait(lambda p=proc: p.k > 1000)
        proc.schedule.lateness.percentiles()
        proc.stop()
        gone = weakref.ref(proc)
        del proc, core, loop
        assert gone() is None, [type(r).__name__ for r in gc.get_referrers(gone())]
    finally:
        gc.enable()


def test_sigint_is_ignored_and_sigterm_ends_it_at_the_safe_voltage(tmp_path):
    tree = make_iio_tree(str(tmp_path / 'iio:device0'), adc_code=2000)
    backend = IioBackend(tree, 0, 0, 16, 10.0, 16, 10.0)
    proc, core, loop = _start(backend)
    loop.set_setpoint(30e-6)
    assert _wait(lambda: read_code(tree) > 1000), 'the loop process drives the DAC file'
    os.kill(proc.proc.pid, signal.SIGINT)          # Ctrl-C reaches the whole group
    k0 = proc.k
    # a thousand ticks after the signal the loop still runs and drives the DAC
    assert _wait(lambda: proc.k > k0 + 1000 or not proc.running, 10.0)
    assert proc.running and read_code(tree) > 1000, 'SIGINT is for the node, not the loop'
    os.kill(proc.proc.pid, signal.SIGTERM)
    assert proc.proc.wait(10) == 0
    assert read_code(tree) == 0, 'SIGTERM: ramped to the safe voltage'
    back = proc.stop()
    assert back is not None and back[0].voltage_v == 0.0


def test_a_burst_of_sigterms_still_ends_it_at_the_safe_voltage(tmp_path):
    """Signals close together (a service manager's TERM beside the parent-death TERM): the
    handler takes no lock, so a second signal inside the first cannot hang the loop process
    with the DAC at its last value (it did with a threading.Event as the stop flag)."""
    tree = make_iio_tree(str(tmp_path / 'iio:device0'), adc_code=2000)
    proc, core, loop = _start(IioBackend(tree, 0, 0, 16, 10.0, 16, 10.0))
    loop.set_setpoint(30e-6)
    assert _wait(lambda: read_code(tree) > 1000), 'the loop process drives the DAC file'
    for _ in range(200):
        os.kill(proc.proc.pid, signal.SIGTERM)
    assert proc.proc.wait(10) == 0, 'the loop process ended'
    assert read_code(tree) == 0, 'ramped to the safe voltage'


def test_a_killed_parent_leaves_the_dac_at_the_safe_voltage(tmp_path):
    """The node's process dies (SIGKILL: no handler runs); the loop process notices
    (PR_SET_PDEATHSIG) and ramps the DAC to the safe voltage by itself."""
    tree = make_iio_tree(str(tmp_path / 'iio:device0'), adc_code=2000)
    script = textwrap.dedent(f'''
        import sys, time
        sys.path.insert(0, {os.path.dirname(__file__)!r})
        from test_loop_process import _start
        from piezo_stage_driver.backends.iio import IioBackend
        proc, core, loop = _start(IioBackend({tree!r}, 0, 0, 16, 10.0, 16, 10.0))
        loop.set_setpoint(30e-6)
        print(proc.proc.pid, flush=True)
        time.sleep(60)
    ''')
    parent = subprocess.Popen([sys.executable, '-c', script], stdout=subprocess.PIPE,
                              text=True)
    try:
        child_pid = int(parent.stdout.readline())
        assert _wait(lambda: read_code(tree) > 1000, 10.0)
        parent.kill()
        parent.wait(10)
        assert _wait(lambda: _ended(child_pid), 10.0), 'the loop process ended with its parent'
        assert read_code(tree) == 0, 'ramped to the safe voltage'
    finally:
        if parent.poll() is None:
            parent.kill()


def test_the_status_block_is_generated_from_one_typed_list():
    """Every slot named once (LoopStatus, then the counters' own dataclasses); read back
    typed."""
    from array import array

    from piezo_runtime.loop_shared import SLOT, STATUS, STATUS_FIELDS, LoopStatus, read_status
    assert len(set(STATUS)) == len(STATUS) == len(SLOT)
    assert STATUS[:len(STATUS_FIELDS)] == STATUS_FIELDS
    block = array('d', [0.0] * len(STATUS))
    block[SLOT['k']], block[SLOT['loop_fault']], block[SLOT['voltage_v']] = 12.0, 1.0, 3.5
    st = read_status(block)
    assert isinstance(st, LoopStatus)
    assert (st.k, st.loop_fault, st.driver_fault, st.voltage_v) == (12, True, False, 3.5)
    assert isinstance(st.k, int) and isinstance(st.loop_fault, bool)
