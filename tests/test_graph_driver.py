"""Driver node graph tests (reliability cases E3 E4 E5 E6): real lifecycle services and topics.

E3/E6 run the node in this process on the fake backend, so every DAC write is in its log;
E4/E5 run `driver_node` as a process on a fake IIO sysfs tree and read what it left there.
"""

import os
import signal
import subprocess
import time

import pytest
import rclpy
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from piezo_common.ros.qos import DATA_QOS
from rclpy.experimental import EventsExecutor
from rclpy.lifecycle import TransitionCallbackReturn
from std_srvs.srv import Trigger

from conftest import installed_executable, spin_until
from driver_util import check_invariants, make_iio_tree, read_code
from piezo_interfaces.msg import CommandVoltage, Displacement
from piezo_stage_driver.backends.fake import FakeBackend

RATE_HZ = 1000.0
SLEW = 2e4          # 20 V per sample at 1 kHz: ramps are visible in the log


class Probe:
    def __init__(self, ctx, *extra_nodes):
        self.node = rclpy.create_node('driver_probe', context=ctx)
        self.ex = EventsExecutor(context=ctx)
        for n in (self.node,) + extra_nodes:
            self.ex.add_node(n)
        self.pub = self.node.create_publisher(CommandVoltage, 'command_voltage', DATA_QOS)
        self.disp = []
        self.node.create_subscription(Displacement, 'displacement', self.disp.append, DATA_QOS)
        self.change = self.node.create_client(ChangeState, '/driver/change_state')
        self.get = self.node.create_client(GetState, '/driver/get_state')

    def spin(self, seconds, command_v=None):
        """Spin for ``seconds``, publishing ``command_v`` at 200 Hz if given."""
        t_end = time.monotonic() + seconds
        t_pub = 0.0
        while (now := time.monotonic()) < t_end:
            if command_v is not None and now >= t_pub:
                self.pub.publish(CommandVoltage(voltage_v=command_v))
                t_pub = now + 0.005
            self.ex.spin_once(timeout_sec=0.001)

    def until(self, predicate, timeout_s=10.0):
        return spin_until(self.ex, predicate, timeout_s)

    def call(self, client, request, timeout_s=10.0):
        assert client.wait_for_service(timeout_sec=timeout_s), client.srv_name
        fut = client.call_async(request)
        assert self.until(fut.done, timeout_s), f'{client.srv_name} did not answer'
        return fut.result()

    def wait_ready(self, timeout_s=20.0):
        """Until get_state answers. A service can be discovered before the server has
        matched our reply reader (a DDS race): an idempotent request, retried, settles it
        before a non-idempotent transition is sent."""
        assert self.get.wait_for_service(timeout_sec=timeout_s), 'driver did not come up'
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            fut = self.get.call_async(GetState.Request())
            if self.until(fut.done, 1.0):
                return fut.result().current_state.label
        raise AssertionError('/driver/get_state never answered')

    def transition(self, tid):
        return self.call(self.change, ChangeState.Request(transition=Transition(id=tid))).success

    def state(self):
        return self.call(self.get, GetState.Request()).current_state.label


def _args(**params):
    base = dict(rate_hz=RATE_HZ, **{'limits.slew_rate_v_per_s': SLEW})
    base.update(params)
    args = ['--ros-args']
    for k, v in base.items():
        args += ['-p', f'{k}:={v}']
    return args


def test_a_transition_the_state_does_not_offer_is_refused_and_the_node_lives_on(rclpy_context):
    """An id the present state has no transition for (activate while unconfigured, a
    deactivate sent twice): success false, and the driver keeps answering. rclpy's own
    service raised out of the executor here and ended the process."""
    from piezo_stage_driver.driver_node import DriverNode
    node = DriverNode(backend_factory=lambda values: FakeBackend(), context=rclpy_context,
                      cli_args=_args(backend='fake'))
    p = Probe(rclpy_context, node)
    try:
        assert p.state() == 'unconfigured'
        assert not p.transition(Transition.TRANSITION_ACTIVATE)
        assert not p.transition(Transition.TRANSITION_DEACTIVATE)
        assert p.state() == 'unconfigured', 'refused, and it still answers'
        assert p.transition(Transition.TRANSITION_CONFIGURE)
        assert not p.transition(Transition.TRANSITION_CONFIGURE), 'configured twice'
        assert p.state() == 'inactive'
    finally:
        p.ex.shutdown()
        node.destroy_node()
        p.node.destroy_node()


def test_a_driver_alone_refuses_the_fast_loop_at_configure_and_says_how_to_run_it(
        rclpy_context):
    """The fast loop is composed from above (piezo_runtime, attached by run_hardware): a
    driver started alone with fast_loop.enabled refuses to configure, writes nothing, and
    its log says what to do; the same node configures on the topic loop."""
    from piezo_stage_driver.driver_node import DriverNode
    fake = FakeBackend()
    node = DriverNode(backend_factory=lambda values: fake, context=rclpy_context,
                      cli_args=_args(backend='fake', **{'fast_loop.enabled': 'true'}))
    said = []
    node.get_logger().error = lambda msg, **kw: said.append(msg)
    try:
        assert node.runtime is None
        assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
        assert node._state_machine.current_state[1] == 'unconfigured'
        assert fake.log == [], 'nothing written'
        assert len(said) == 1 and 'fast_loop.enabled needs the fast loop' in said[0] \
            and 'run_hardware' in said[0] and 'fast_loop.enabled false' in said[0], said
        node.set_parameters([rclpy.parameter.Parameter('fast_loop.enabled', value=False)])
        assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
        assert node._state_machine.current_state[1] == 'inactive'
    finally:
        node.destroy_node()


def test_e6_lifecycle_sweep_and_e3_watchdog_in_process(rclpy_context):
    from piezo_stage_driver.driver_node import DriverNode
    fake = FakeBackend()
    node = DriverNode(backend_factory=lambda values: fake, context=rclpy_context,
                      cli_args=_args(backend='fake', **{'watchdog.timeout_s': 0.2}))
    p = Probe(rclpy_context, node)
    try:
        assert p.state() == 'unconfigured' and fake.log == []
        assert p.transition(Transition.TRANSITION_CONFIGURE)
        assert p.state() == 'inactive' and fake.log[-1][2] == 0       # configure wrote 0 V
        n_configured = len(fake.log)
        p.spin(0.3, command_v=90.0)                                    # inactive: ignored
        assert len(fake.log) == n_configured and p.disp == []
        assert p.transition(Transition.TRANSITION_ACTIVATE)
        p.spin(0.5, command_v=90.0)
        assert node.core.voltage_v == 90.0 and len(p.disp) > 100
        assert p.transition(Transition.TRANSITION_DEACTIVATE)
        assert node.core.voltage_v == 0.0
        n_deactivated = len(fake.log)
        p.spin(0.3, command_v=90.0)
        assert len(fake.log) == n_deactivated                           # no writes inactive
        assert p.transition(Transition.TRANSITION_ACTIVATE)
        p.spin(0.1)                                                     # holds: bumpless
        assert node.core.voltage_v == 0.0
        p.spin(0.3, command_v=50.0)
        assert node.core.voltage_v == 50.0
        # E3: the command publisher stops -> watchdog -> ramp to safe, latched
        t_stop = time.monotonic()
        assert p.until(lambda: node.core.fault, 5.0)
        assert time.monotonic() - t_stop >= 0.15, 'the watchdog tripped before its timeout'
        p.spin(0.1)
        assert 'watchdog' in node.core.fault_reason and node.core.voltage_v == 0.0
        p.spin(0.2, command_v=70.0)                                     # latched: ignored
        assert node.core.voltage_v == 0.0
        reset = p.call(p.node.create_client(Trigger, '/driver/reset_fault'), Trigger.Request())
        assert reset.success and 'watchdog' in reset.message
        p.spin(0.3, command_v=70.0)
        assert node.core.voltage_v == 70.0
        assert p.transition(Transition.TRANSITION_DEACTIVATE)
        assert p.transition(Transition.TRANSITION_CLEANUP)
        assert p.state() == 'unconfigured' and not fake.is_open
        assert p.transition(Transition.TRANSITION_UNCONFIGURED_SHUTDOWN)
        assert p.state() == 'finalized'
        assert check_invariants(fake.log, slew_v_per_s=SLEW, rate_hz=RATE_HZ) > 500
        assert fake.log[-1][2] == 0
    finally:
        p.ex.shutdown()
        node.destroy_node()
        p.node.destroy_node()


def _start_driver(tree, **params):
    exe = installed_executable('piezo_stage_driver', 'driver_node')
    return subprocess.Popen([exe] + _args(backend='iio', **{'iio.device_path': tree},
                                          **params),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


@pytest.mark.parametrize('signum', [signal.SIGTERM, signal.SIGINT])
def test_e4_signal_leaves_the_safe_voltage_in_sysfs(tmp_path, rclpy_context, signum):
    tree = make_iio_tree(str(tmp_path / 'iio:device0'))
    proc = _start_driver(tree, **{'watchdog.timeout_s': 2.0})
    p = Probe(rclpy_context)
    try:
        assert p.wait_ready() == 'unconfigured'
        assert p.transition(Transition.TRANSITION_CONFIGURE)
        assert p.transition(Transition.TRANSITION_ACTIVATE)
        p.spin(0.5, command_v=120.0)
        held = read_code(tree)
        assert held == round(120.0 / 15 / (10 / 65536))                 # 52429
        proc.send_signal(signum)
        out, _ = proc.communicate(timeout=10)
        assert proc.returncode == 0
        assert read_code(tree) == 0
        assert 'written directly' in out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        p.ex.shutdown()
        p.node.destroy_node()


def test_e5_restart_with_140_v_held_comes_up_at_the_safe_voltage(tmp_path, rclpy_context):
    code_140 = round(140.0 / 15 / (10 / 65536))
    tree = make_iio_tree(str(tmp_path / 'iio:device0'), dac_code=code_140)
    proc = _start_driver(tree)
    p = Probe(rclpy_context)
    try:
        assert p.wait_ready() == 'unconfigured'
        assert read_code(tree) == code_140            # unconfigured: nothing written
        assert p.transition(Transition.TRANSITION_CONFIGURE)
        assert read_code(tree) == 0
        assert p.transition(Transition.TRANSITION_ACTIVATE)
        p.spin(0.5)                                   # no command: holds the safe voltage
        assert read_code(tree) == 0
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
        p.ex.shutdown()
        p.node.destroy_node()
    assert proc.returncode == 0 and os.path.exists(tree)


def test_driver_refuses_to_activate_beside_a_compensation_node_at_another_rate(rclpy_context):
    """Driver at 1 kHz, compensation node at 2 kHz: configure works, activate is refused with
    both rates in the reason, and nothing but the configure writes reaches the DAC."""
    from piezo_compensation.compensation_node import CompensationNode
    from piezo_stage_driver.driver_node import DriverNode
    fake = FakeBackend()
    node = DriverNode(backend_factory=lambda values: fake, context=rclpy_context,
                      cli_args=_args(backend='fake'))
    comp = CompensationNode(context=rclpy_context, cli_args=[
        '--ros-args', '-p', 'rate_hz:=2000.0', '-p', 'notch.f0_hz:=800.0'])
    p = Probe(rclpy_context, node, comp)
    try:
        assert p.transition(Transition.TRANSITION_CONFIGURE)
        assert p.until(lambda: node.rate_check.rate_hz == 2000.0, 10), 'rate never read'
        n_configured = len(fake.log)
        assert not p.transition(Transition.TRANSITION_ACTIVATE)
        assert p.state() == 'inactive'
        why = node.rate_check.mismatch(node.core.cfg.rate_hz)
        assert '1000 Hz' in why and '2000 Hz' in why
        p.spin(0.2, command_v=50.0)
        assert len(fake.log) == n_configured
    finally:
        for n in (node, comp):
            p.ex.remove_node(n)
            n.destroy_node()
        p.ex.remove_node(p.node)
        p.node.destroy_node()
        p.ex.shutdown()


def test_a_rate_mismatch_learnt_after_activation_latches_a_fault(rclpy_context):
    """With the check off at activation (``controller_node:=''``), a controller rate that
    arrives later and differs latches the safe state."""
    from piezo_stage_driver.driver_node import DriverNode
    fake = FakeBackend()
    node = DriverNode(backend_factory=lambda values: fake, context=rclpy_context,
                      cli_args=_args(backend='fake', controller_node="''"))
    p = Probe(rclpy_context, node)
    try:
        assert p.transition(Transition.TRANSITION_CONFIGURE)
        assert p.transition(Transition.TRANSITION_ACTIVATE)
        p.spin(0.2, command_v=30.0)
        assert not node.core.fault
        node.rate_check.rate_hz = 4000.0
        node.on_controller_rate(4000.0)
        assert node.core.fault and 'rate mismatch' in node.core.fault_reason
        p.spin(0.3, command_v=30.0)
        assert node.core.voltage_v == 0.0                 # ramped to the safe voltage
        check_invariants(fake.log, slew_v_per_s=SLEW, rate_hz=RATE_HZ)
    finally:
        p.ex.remove_node(node)
        node.destroy_node()
        p.ex.remove_node(p.node)
        p.node.destroy_node()
        p.ex.shutdown()
