"""`ros2 param dump` then `ros2 param load` on every node, and the YAML our tools write.

`ros2 param load` is rclpy's ``AsyncParameterClient.load_parameter_file``; it re-reads each
value through ``str()`` and a YAML 1.1 type guess, so a double like 3e-05 (no dot in its
mantissa) arrives as the string '3e-05'. The nodes take such text as the number it spells
(``ros.params.numbers_given_as_text``); without that, this test fails on
``divergence.error_max_m`` (3e-05) and friends.
"""

import pytest
import rclpy
import yaml
from rclpy.experimental import EventsExecutor
from rclpy.parameter_client import AsyncParameterClient

from conftest import spin_until
from piezo_compensation.tools.param_files import write_parameter_file


def _plain(v):
    return v if isinstance(v, (bool, int, float, str)) else list(v)


def _dump(node, path):
    """What ``ros2 param dump`` writes: every parameter of the node under its full name."""
    values = {n: _plain(p.value) for n, p in node.get_parameters_by_prefix('').items()}
    with open(path, 'w') as f:
        yaml.dump({node.get_fully_qualified_name(): {'ros__parameters': values}}, f)
    return values


def _load(ctx, node, path):
    """``ros2 param load`` of ``path`` into ``node``; returns {name: (successful, reason)}."""
    client_node = rclpy.create_node('param_loader', context=ctx)
    ex = EventsExecutor(context=ctx)
    for n in (node, client_node):
        ex.add_node(n)
    try:
        client = AsyncParameterClient(client_node, node.get_fully_qualified_name())
        assert client.wait_for_services(timeout_sec=10)
        fut = client.load_parameter_file(str(path))
        assert spin_until(ex, fut.done, 10)
        with open(path) as f:
            names = list(yaml.safe_load(f)[node.get_fully_qualified_name()]['ros__parameters'])
        return {n: (r.successful, r.reason) for n, r in zip(names, fut.result().results)}
    finally:
        for n in (node, client_node):
            ex.remove_node(n)
        client_node.destroy_node()
        ex.shutdown()


def _make(kind, ctx):
    if kind == 'compensation':
        from piezo_compensation.compensation_node import CompensationNode
        return CompensationNode(context=ctx)
    if kind == 'sim':
        from piezo_sim.sim_node import SimNode
        return SimNode(context=ctx)
    from piezo_stage_driver.driver_node import DriverNode
    return DriverNode(context=ctx)


@pytest.mark.parametrize('kind', ['compensation', 'driver', 'sim'])
def test_dump_then_load_restores_every_writable_parameter(rclpy_context, tmp_path, kind):
    node = _make(kind, rclpy_context)
    try:
        values = _dump(node, tmp_path / 'dump.yaml')
        assert any(isinstance(v, float) and 'e' in str(v) and '.' not in str(v)
                   for v in values.values()) or kind == 'driver', \
            'the node must have a double that prints without a dot, or the test shows nothing'
        results = _load(rclpy_context, node, tmp_path / 'dump.yaml')
        for name, (ok, reason) in results.items():
            read_only = node.describe_parameter(name).read_only
            assert ok or read_only, f'{name}: {reason}'
            assert _plain(node.get_parameter(name).value) == values[name], name
    finally:
        node.destroy_node()


def test_tool_yaml_with_exponent_values_loads(rclpy_context, tmp_path):
    """A parameter file as the tools write it, with values that print as 3e-05, 1e-06."""
    from piezo_compensation.compensation_node import CompensationNode
    node = CompensationNode(context=rclpy_context)
    try:
        path = tmp_path / 'tool.yaml'
        write_parameter_file(path, {'divergence.error_max_m': 3e-05,
                                    'limits.position_min_m': 1e-06,
                                    'hysteresis.weights': [-1e-05] + [0.0] * 9},
                             'written by the test', node_name='/compensation')
        results = _load(rclpy_context, node, path)
        assert all(ok for ok, _ in results.values()), results
        assert node.get_parameter('divergence.error_max_m').value == 3e-05
        assert node.get_parameter('hysteresis.weights').value[0] == -1e-05
    finally:
        node.destroy_node()
