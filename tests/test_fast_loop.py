"""The fast loop: read -> control -> write in one thread, every sample in the ring, batches
on the topics, the sim backend, and the safe voltage on SIGTERM (no timing asserted here:
rates and lateness are measured by benchmarks/bench_hardware_rate.py)."""

import os
import signal
import subprocess
import sys
import threading

import numpy as np
import pytest

from conftest import installed_executable
from driver_util import close_hardware_nodes, make_iio_tree, read_code, wait_for
from piezo_compensation.core.control_loop import ControlLoop
from piezo_compensation.core.parameters import default_values, settings_from_values
from piezo_runtime.fast_loop import FAULT, FastLoop, SampleRing
from piezo_sim.driver_backend import SimBackend
from piezo_stage_driver.backends.fake import FakeBackend
from piezo_stage_driver.driver_core import DriverConfig, DriverCore

RATE = 5000.0
HW_YAML = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), 'src',
                       'piezo_bringup', 'config', 'hardware.yaml')




def _loop(setpoint_m=20e-6):
    v = default_values()
    v.update({'rate_hz': RATE, 'notch.f0_hz': 0.4 * RATE, 'lockstep': False})
    loop = ControlLoop(settings_from_values(v), lockstep=False)
    loop.set_setpoint(setpoint_m)
    return loop


class RecordingLoop:
    """A ControlLoop whose every step is kept (to check what the DAC got against it)."""

    def __init__(self, loop):
        self.loop = loop
        self.steps = []

    def step(self, k, y, sat=False):
        rec = self.loop.step(k, y, sat)
        self.steps.append((k, y, rec.voltage_v))
        return rec

    def service_learning(self):
        return self.loop.service_learning()

    def __getattr__(self, name):          # fault, fault_reason, latch_fault, reset_fault
        return getattr(self.loop, name)


def test_every_tick_reads_steps_and_writes_and_the_ring_holds_every_sample():
    backend = FakeBackend(log_limit=None)
    core = DriverCore(DriverConfig(rate_hz=RATE), backend)
    core.configure()
    core.activate()
    ctl = RecordingLoop(_loop())
    fl = FastLoop(core, ctl, RATE, ring=SampleRing(1 << 14), priority=0)
    writes_before = len(backend.log)
    fl.start()
    assert wait_for(lambda: fl.k > 2500), f'the loop ticked {fl.k} times in 30 s'
    fl.stop()
    n = fl.k
    assert n > 2500 and not fl.running and fl.exceptions == 0
    ks = [s[0] for s in ctl.steps]
    assert ks == list(range(n)), 'one controller step per tick, indices in order'
    # each tick wrote exactly once, the voltage the controller computed (within the limiter,
    # which only slews here: the controller's own last stage has the same limits)
    log = list(backend.log)[writes_before:]
    assert len(log) == n
    np.testing.assert_allclose([w[1] * 15.0 for w in log], [s[2] for s in ctl.steps],
                               atol=15.0 * 10.0 / 65535)
    first, lost, cols = fl.ring.read(0, n)
    assert (first, lost) == (0, 0) and len(cols['t_s']) == n
    np.testing.assert_array_equal(cols['position_m'], [s[1] for s in ctl.steps])
    assert np.all(np.diff(cols['t_s']) > 0)
    assert not any(f & FAULT for f in cols['flags'])
    # the stage moved to the setpoint through the fake loopback
    assert cols['position_m'][-1] == pytest.approx(20e-6, rel=0.05)


def test_a_reader_that_falls_behind_is_told_how_many_samples_it_lost():
    ring = SampleRing(16)
    for k in range(40):
        ring.cols['voltage_v'][k % 16] = float(k)
        ring.written += 1
    first, lost, cols = ring.read(0, 100)
    assert first == 40 - 16 + 1 and lost == first
    assert list(cols['voltage_v']) == [float(k) for k in range(first, 40)]
    first, lost, cols = ring.read(40, 100)
    assert (first, lost, len(cols['voltage_v'])) == (40, 0, 0)


def test_an_exception_in_a_tick_latches_the_fault_and_the_loop_ramps_to_safe():
    core = DriverCore(DriverConfig(rate_hz=RATE), FakeBackend(log_limit=None))
    core.configure()
    core.activate()
    loop = _loop(50e-6)

    class Failing(RecordingLoop):
        def step(self, k, y, sat=False):
            if k == 300:
                raise RuntimeError('boom')
            return super().step(k, y, sat)

    fl = FastLoop(core, Failing(loop), RATE, priority=0)
    fl.start()
    assert wait_for(lambda: fl.k > 1500 and core.voltage_v == 0.0), \
        f'{fl.k} ticks, DAC at {core.voltage_v} V'
    fl.stop()
    assert fl.exceptions == 1 and 'boom' in core.fault_reason     # k 300 only
    assert fl.k > 1000, 'the loop kept running after the exception'
    assert fl.ring.written == fl.k, 'the ring index stays the sample index'
    _, _, cols = fl.ring.read(0, fl.k)
    assert cols['flags'][300] & FAULT and np.isnan(cols['reference_m'][300])
    assert core.voltage_v == 0.0, 'ramped to the safe voltage'


def test_the_sim_backend_is_the_plant_in_the_loop():
    """Sim backend at the driver's rate: a closed loop on it settles on the setpoint."""
    backend = SimBackend(RATE)
    core = DriverCore(DriverConfig(rate_hz=RATE), backend)
    core.configure()
    core.activate()
    loop = _loop(30e-6)
    for k in range(int(RATE)):                      # 1 s, stepped by hand (no timing)
        s = core.read_sample()
        rec = loop.step(k, s.position_m, s.saturated)
        core.on_command(rec.voltage_v, k / RATE)
        core.write_command(k / RATE)
    assert backend.plant.true_position_m == pytest.approx(30e-6, abs=0.3e-6)
    assert 0.0 < core.voltage_v < 150.0


@pytest.mark.parametrize('backend', ['iio', 'sim'])
def test_run_hardware_fast_records_contiguous_batches_and_sigterm_leaves_it_safe(
        tmp_path, backend):
    """run_hardware on hardware.yaml with the fast loop (iio backend on a fake sysfs tree,
    or the sim backend), record_bag recording the batch topics in another process: every
    sample index once, in order; SIGTERM leaves the DAC at the safe voltage."""
    from piezo_compensation.tools.bag_io import read_batches
    tree = make_iio_tree(str(tmp_path / 'iio:device0'), adc_code=2000)
    exe = installed_executable('piezo_bringup', 'run_hardware')
    args = [exe, '--params-file', HW_YAML, '-p', 'fast_loop.enabled:=true',
            '-p', 'rate_hz:=5000.0', '-p', 'watchdog.timeout_s:=1.0']
    # iio: hardware.yaml's backend on a fake sysfs tree (the file is the DAC)
    args += ['-p', f'iio.device_path:={tree}'] if backend == 'iio' else ['-p', 'backend:=sim']
    bag = str(tmp_path / 'bag')
    from piezo_common.ros.qos import BATCH_QOS

    from graph_util import TopicWatch
    from piezo_interfaces.msg import ControllerStateBatch, DisplacementBatch
    topics = {'controller_state_batch': (ControllerStateBatch, BATCH_QOS),
              'displacement_batch': (DisplacementBatch, BATCH_QOS)}
    watch = TopicWatch(topics)
    rec = subprocess.Popen([sys.executable, '-m', 'piezo_bringup.record_bag', '--out', bag,
                            *topics], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                           text=True)
    rec_lines: list[str] = []
    threading.Thread(target=lambda: rec_lines.extend(rec.stdout), daemon=True).start()
    hw = None
    lines = []
    try:
        watch.wait(lambda: all(watch.subscribers(t) >= 2 for t in topics),
                   'record_bag to subscribe to the batch topics')
        hw = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        # until the loop runs (the loop process takes a second or two to start) ...
        for line in hw.stdout:
            lines.append(line)
            if 'fast loop at' in line or 'failed' in line:
                break
        # ... and the recorder has its first batch of each topic (a subscriber seen on the
        # graph is not yet one the publisher sends to: under load it matches seconds later),
        # then 200 batches more (~2 s of samples at 100 batches a second) on each topic
        watch.wait(lambda: hw.poll() is not None or
                   sum('first message received' in x for x in rec_lines) == len(topics),
                   'record_bag to receive the first batch of each topic')
        seen = dict(watch.counts)
        watch.wait(lambda: hw.poll() is not None or
                   all(watch.counts[t] > seen[t] + 200 for t in topics),
                   '200 batches of each topic from run_hardware after record_bag had one')
        hw.send_signal(signal.SIGTERM)
        out, _ = hw.communicate(timeout=20)
        out = ''.join(lines) + out
    finally:
        if hw is not None and hw.poll() is None:
            hw.kill()
        watch.close()
        rec.send_signal(signal.SIGINT)
        rec.wait(timeout=20)
    assert hw.returncode == 0, out
    assert 'fast loop at 5000 Hz in process' in out and 'written directly' in out, out
    if backend == 'iio':
        assert read_code(tree) == 0, 'the DAC file holds the safe voltage (0 V) after SIGTERM'
    for topic in ('controller_state_batch', 'displacement_batch'):
        k = read_batches(bag, topic, ('sample_index', 'measured_m' if 'state' in topic
                                      else 'position_m'))['sample_index']
        assert len(k) > 5000, (topic, len(k))
        assert np.array_equal(k, np.arange(k[0], k[0] + len(k))), f'{topic}: a gap'


def test_a_loop_process_that_dies_leaves_a_fault_and_the_driver_ramps_from_what_the_dac_holds(
        tmp_path, rclpy_context):
    """The loop process is SIGKILLed while it drives the DAC (no hand-back): the driver
    takes its own copies back, reads back the voltage the DAC holds, latches a fault on both
    nodes and ramps from there to the safe voltage at deactivate."""
    from rclpy.experimental import EventsExecutor

    from conftest import spin_until
    from piezo_bringup.run_graph import ros_args
    from piezo_bringup.run_hardware import activate, make_hardware_nodes
    from piezo_runtime.loop_process import LoopProcess
    tree = make_iio_tree(str(tmp_path / 'iio:device0'), adc_code=2000)
    slow = tmp_path / 'driver_slew.yaml'          # the driver's ramps: 4 V a sample
    slow.write_text('/**/driver:\n  ros__parameters:\n    limits.slew_rate_v_per_s: 20000.0\n')
    args = ros_args([HW_YAML, str(slow)], use_sim_time=False,
                    extra=['-p', f'iio.device_path:={tree}', '-p', 'rate_hz:=5000.0',
                           '-p', 'watchdog.timeout_s:=1.0'])
    driver, comp = make_hardware_nodes(args, context=rclpy_context)
    ex = EventsExecutor(context=rclpy_context)
    for n in (driver, comp):
        ex.add_node(n)
    try:
        activate(driver)
        assert isinstance(driver.runtime.fast, LoopProcess)
        # who publishes what, as in every mode: the controller's topics from the
        # compensation node, the displacement from the driver (never command_voltage)
        controller_topics = ('/command_voltage', '/controller_state', '/command_voltage_batch',
                             '/controller_state_batch')

        def publishers(topic):
            return sorted(i.node_name for i in driver.get_publishers_info_by_topic(topic))
        assert spin_until(ex, lambda: all(publishers(t) == ['compensation']
                                          for t in controller_topics), 5), \
            {t: publishers(t) for t in controller_topics}
        assert publishers('/displacement_batch') == ['driver']
        # the fake sysfs ADC reads a fixed code (2.3 um) below the setpoint: the integrator
        # winds the output up (an error under the 30 um divergence bound: no fault yet)
        comp.loop.set_setpoint(25e-6)
        assert spin_until(ex, lambda: read_code(tree) > 20000, 10), \
            (read_code(tree), comp.loop.fault_reason, driver.core.fault_reason)   # > 45 V
        os.kill(driver.runtime.fast.proc.pid, signal.SIGKILL)
        driver.runtime.fast.proc.wait(10)
        held = read_code(tree)
        assert held > 20000, 'killed: nothing ramped the DAC'
        driver.trigger_deactivate()
        assert 'ended without handing back' in driver.core.fault_reason
        assert comp.loop.fault and 'ended without handing back' in comp.loop.fault_reason
        assert read_code(tree) == 0, 'ramped from what the DAC held to the safe voltage'
        # the ramp started at the read-back voltage (> 45 V): >= 11 slew-limited writes
        assert driver.core.n.slew_limited >= 11
    finally:
        close_hardware_nodes(ex, driver, comp)


def _tick(fl, start, n=1):
    """Ticks ``start`` .. ``start + n - 1`` of a fast loop stepped by hand (no thread, no
    timing)."""
    for k in range(start, start + n):
        fl._tick(k / RATE)


def _coupled_pair():
    """A fake-backend driver and a controller in one hand-stepped fast loop, 500 ticks on."""
    core = DriverCore(DriverConfig(rate_hz=RATE), FakeBackend(log_limit=None))
    core.configure()
    core.activate()
    loop = _loop(30e-6)
    fl = FastLoop(core, loop, RATE, ring=SampleRing(1 << 12))
    _tick(fl, 0, 500)
    return core, loop, fl


def test_a_driver_fault_latches_the_controller_and_one_reset_clears_both():
    core, loop, fl = _coupled_pair()
    assert not core.fault and not loop.fault and core.voltage_v > 10.0
    core.latch_fault('DAC write failed on 3 samples in a row')
    _tick(fl, 500)                          # the controller latches at this tick
    integral = loop.chain.pi.integral
    _tick(fl, 501, 1999)
    assert loop.fault and loop.fault_reason == 'driver: DAC write failed on 3 samples in a row'
    assert core.voltage_v == 0.0, 'the driver ramped to the safe voltage'
    assert loop.chain.pi.integral == integral, 'integrator frozen while faulted'
    loop.reset_fault()                      # the compensation node's ~/reset_fault alone
    _tick(fl, 2500)
    assert not core.fault and not loop.fault, 'one reset clears the stage'
    _tick(fl, 2501, 3000)
    assert core.voltage_v > 10.0, 'the stage tracks again'


def test_a_controller_fault_latches_the_driver_and_the_driver_reset_clears_both():
    core, loop, fl = _coupled_pair()
    loop.latch_fault('divergence: tracking error beyond bound')
    _tick(fl, 500, 2000)
    assert core.fault_reason == 'compensation: divergence: tracking error beyond bound'
    assert core.voltage_v == 0.0
    core.reset_fault()                      # the driver's ~/reset_fault alone
    _tick(fl, 2500)
    assert not core.fault and not loop.fault
