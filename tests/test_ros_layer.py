"""The ROS layer every node uses: typed parameter declaration through rclpy's public API
(whole numbers taken as the doubles they mean, other mismatches refused with the name), and
an executable's answer to a bad start-up parameter: one FATAL line, exit code 2."""

import subprocess

import pytest
import rclpy
from rcl_interfaces.msg import ParameterType

from conftest import installed_executable
from piezo_compensation.ros.params import declare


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
