"""The ROS layer every node uses: typed parameter declaration through rclpy's public API
(whole numbers taken as the doubles they mean, other mismatches refused with the name), and
an executable's answer to a bad start-up parameter: one FATAL line, exit code 2."""

import subprocess

import pytest
import rclpy
from piezo_common.ros.params import declare
from rcl_interfaces.msg import ParameterType

from conftest import installed_executable


def _node(ctx, *overrides):
    args = ['--ros-args']
    for o in overrides:
        args += ['-p', o]
    return rclpy.create_node('declare_probe', context=ctx, cli_args=args)


def test_a_whole_number_for_a_double_is_that_double(rclpy_context):
    node = _node(rclpy_context, 'rate_hz:=20000', 'weights:=[1, 0, 2]')
    try:
        assert declare(node, 'rate_hz', 1000.0, 'rate [Hz]') == 20000.0
        assert node.describe_parameter('rate_hz').type == ParameterType.PARAMETER_DOUBLE
        assert isinstance(node.get_parameter('rate_hz').value, float)
        assert list(declare(node, 'weights', [0.5], 'weights [-]')) == [1.0, 0.0, 2.0]
        assert declare(node, 'untouched', 3.5, 'no override') == 3.5
    finally:
        node.destroy_node()


def test_a_wrong_type_is_refused_naming_the_parameter(rclpy_context):
    node = _node(rclpy_context, 'pi.kp:=abc')
    try:
        with pytest.raises(ValueError, match=r"pi\.kp:='abc' is not a double"):
            declare(node, 'pi.kp', 0.1, 'gain')
    finally:
        node.destroy_node()


@pytest.mark.parametrize('pkg, exe', [('piezo_compensation', 'compensation_node'),
                                      ('piezo_sim', 'sim_node')])
def test_a_bad_start_up_parameter_ends_in_one_fatal_line_and_exit_2(pkg, exe):
    out = subprocess.run([installed_executable(pkg, exe), '--ros-args', '-p', 'rate_hz:=fast'],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out.stderr
    fatal = [line for line in out.stderr.splitlines() if 'FATAL' in line]
    assert len(fatal) == 1 and 'rate_hz' in fatal[0], out.stderr
    assert 'Traceback' not in out.stderr


def test_an_executable_stops_when_the_process_that_started_it_ends(tmp_path):
    """``ros2 run`` or ``ros2 launch`` killed must not leave the stage running as an orphan:
    the kernel sends SIGTERM (``runner.stop_with_parent``), which stops it the ordinary way."""
    import os
    import signal
    import time
    log = tmp_path / 'run_graph.log'
    # a stand-in for `ros2 run`: a parent that starts run_graph and waits for it
    parent = subprocess.Popen(
        ['bash', '-c', f'"{installed_executable("piezo_bringup", "run_graph")}" '
         f'--namespace /orphan_check > "{log}" 2>&1 & echo $!; wait'],
        stdout=subprocess.PIPE, text=True)
    child = int(parent.stdout.readline())

    def text():                                     # the child's shell may not have made it yet
        return log.read_text() if log.exists() else ''
    deadline = time.monotonic() + 60
    while 'starting the lockstep clock' not in text() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert 'starting the lockstep clock' in text(), text()
    parent.send_signal(signal.SIGKILL)              # the parent gone without a word
    parent.wait(timeout=10)
    deadline = time.monotonic() + 30
    while os.path.exists(f'/proc/{child}') and time.monotonic() < deadline:
        try:                                        # reap it if it is ours (it is not)
            os.waitpid(child, os.WNOHANG)
        except ChildProcessError:
            pass
        if 'Z' in open(f'/proc/{child}/stat').read().split()[2:3]:
            break                                   # a zombie waiting for init: ended
        time.sleep(0.1)
    alive = os.path.exists(f'/proc/{child}') and \
        open(f'/proc/{child}/stat').read().split()[2] != 'Z'
    if alive:
        os.kill(child, signal.SIGKILL)
    assert not alive, f'run_graph (pid {child}) still ran 30 s after its parent died:\n' \
                      + text()[-2000:]


def test_the_state_flags_of_the_code_are_the_messages_constants():
    """One meaning for each bit: piezo_common.flags (what the loops write, without ROS)
    and the constants of ControllerStateBatch (what a subscriber reads)."""
    from piezo_common import flags
    from piezo_interfaces.msg import ControllerStateBatch
    consts = {name: getattr(ControllerStateBatch, name) for name in dir(ControllerStateBatch)
              if name.isupper() and isinstance(getattr(ControllerStateBatch, name), int)}
    assert consts == {name.upper(): bit for name, bit in flags.FLAG_BITS.items()}
    assert all(getattr(flags, name) == bit for name, bit in consts.items())
