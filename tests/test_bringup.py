"""Bringup: the parameter YAML matches the nodes, the hardware graph runs on its YAML, and the
launch files name executables and files that exist.

`ros2 launch` is not on PyPI, so here the launch files are checked statically (they run with
a Jazzy `ros2 launch`, tried by hand); the in-process runners start the same nodes with the
same YAML.
"""

import ast
import os
import subprocess
import sys
import threading

import pytest
import rclpy
import yaml
from piezo_common.ros.qos import DATA_QOS, STATE_QOS
from rclpy.experimental import EventsExecutor

from conftest import INSTALL, ROOT, installed_executable, spin_until
from piezo_interfaces.msg import ControllerState, Setpoint

CONFIG = os.path.join(ROOT, 'src', 'piezo_bringup', 'config')
LAUNCH = os.path.join(ROOT, 'src', 'piezo_bringup', 'launch')


def _node_classes():
    from piezo_compensation.compensation_node import CompensationNode
    from piezo_sim.sim_node import SimNode
    from piezo_stage_driver.driver_node import DriverNode
    return {'sim': SimNode, 'compensation': CompensationNode, 'driver': DriverNode}


@pytest.mark.parametrize('name', ['sim.yaml', 'hardware.yaml', 'hardware_topic_loop.yaml'])
def test_every_yaml_parameter_is_declared_by_its_node(name, rclpy_context):
    with open(os.path.join(CONFIG, name)) as f:
        doc = yaml.safe_load(f)
    classes = _node_classes()
    for key, body in doc.items():
        node_name = key.split('/')[-1]           # '/**/sim' matches a sim in any namespace
        node = classes[node_name](context=rclpy_context)
        declared = set(node._parameters)
        unknown = set(body['ros__parameters']) - declared
        node.destroy_node()
        assert not unknown, f'{name}: {node_name} does not declare {sorted(unknown)}'


@pytest.mark.parametrize('name', ['hardware.yaml', 'hardware_topic_loop.yaml'])
def test_hardware_graph_on_its_yaml_tracks_a_setpoint_on_the_fake_backend(name, rclpy_context):
    """hardware.yaml: the fast loop in its process, 10 kHz, notch on; the topic-loop file:
    the compensation node stepping on displacement messages (here in one process)."""
    from piezo_bringup.run_graph import ros_args
    from piezo_bringup.run_hardware import activate, make_hardware_nodes
    from piezo_stage_driver.driver_node import write_safe_voltage_at_exit
    extra = ['-p', 'backend:=fake']
    if name == 'hardware_topic_loop.yaml':
        # its 0.05 s watchdogs fault when this process stalls that long (a loaded machine);
        # that path's known limit (README), not what this test is about
        extra += ['-p', 'watchdog.timeout_s:=0.5']
    args = ros_args([os.path.join(CONFIG, name)], use_sim_time=False, extra=extra)
    driver, comp = make_hardware_nodes(args, context=rclpy_context)
    assert driver.fast_mode == (name == 'hardware.yaml')
    probe = rclpy.create_node('probe', context=rclpy_context)
    states = []
    probe.create_subscription(ControllerState, 'controller_state', states.append, STATE_QOS)
    pub = probe.create_publisher(Setpoint, 'setpoint', DATA_QOS)
    ex = EventsExecutor(context=rclpy_context)
    for n in (driver, comp, probe):
        ex.add_node(n)
    try:
        activate(driver)
        assert spin_until(ex, lambda: len(states) > 50, 10)
        target = 10e-6

        def tracking():
            pub.publish(Setpoint(position_m=target))
            return abs(states[-1].measured_m - target) < 0.01 * target
        assert spin_until(ex, tracking, 15), states[-1]
        assert driver.core.n.faults == 0 and comp.loop.counters.faults == 0
    finally:
        write_safe_voltage_at_exit(driver, [])
        # the fake backend the driver holds (the loop process's, handed back) at 0 V
        assert driver.core.backend.log[-1][2] == 0
        for n in (driver, comp, probe):
            ex.remove_node(n)
            n.destroy_node()
        ex.shutdown()


def test_run_hardware_executable_runs_and_exits_at_the_safe_voltage():
    exe = installed_executable('piezo_bringup', 'run_hardware')
    out = subprocess.run([exe, '--params-file', os.path.join(CONFIG, 'hardware.yaml'),
                          '-p', 'backend:=fake', '--duration-s', '1.5'],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert 'safe voltage 0.000 V written' in out.stderr


def _launch_nodes(path):
    """(package, executable) of every Node/LifecycleNode call in a launch file."""
    tree = ast.parse(open(path).read())
    found = []
    for call in ast.walk(tree):
        if isinstance(call, ast.Call) and getattr(call.func, 'id', '') in ('Node',
                                                                           'LifecycleNode'):
            kw = {k.arg: k.value.value for k in call.keywords
                  if isinstance(k.value, ast.Constant)}
            found.append((kw['package'], kw['executable']))
    return found


@pytest.mark.parametrize('name, expected', [
    ('sim.launch.py', {('piezo_sim', 'sim_node'), ('piezo_compensation', 'compensation_node')}),
    ('hardware.launch.py', {('piezo_bringup', 'run_hardware'),
                            ('piezo_stage_driver', 'driver_node'),
                            ('piezo_compensation', 'compensation_node')})])
def test_launch_files_start_installed_executables_with_installed_yaml(name, expected):
    path = os.path.join(INSTALL, 'piezo_bringup', 'share', 'piezo_bringup', 'launch', name)
    assert os.path.exists(path), 'launch file not installed'
    compile(open(path).read(), path, 'exec')
    nodes = set(_launch_nodes(path))
    assert nodes == expected
    for pkg, exe in nodes:
        assert os.access(installed_executable(pkg, exe), os.X_OK), (pkg, exe)
    yaml_name = name.replace('.launch.py', '.yaml')
    assert os.path.exists(os.path.join(INSTALL, 'piezo_bringup', 'share', 'piezo_bringup',
                                       'config', yaml_name))
    assert 'OpaqueFunction(function=discovery_launch_actions)' in open(path).read()
    if name == 'hardware.launch.py':     # the stage file goes on top of the hardware file
        text = open(path).read()
        assert "DeclareLaunchArgument('stage_file'" in text and 'files.append(stage)' in text
        # run_hardware (one process, the fast loop) by default; two processes on topics with
        # topic_loop:=true, on their own file
        assert "DeclareLaunchArgument('topic_loop', default_value='false'" in text
        assert os.path.exists(os.path.join(INSTALL, 'piezo_bringup', 'share', 'piezo_bringup',
                                           'config', 'hardware_topic_loop.yaml'))


def test_multi_stage_launch_runs_one_run_graph_process_per_stage():
    path = os.path.join(INSTALL, 'piezo_bringup', 'share', 'piezo_bringup', 'launch',
                        'multi_stage.launch.py')
    text = open(path).read()
    compile(text, path, 'exec')
    assert set(_launch_nodes(path)) == {('piezo_bringup', 'run_graph')}
    assert os.access(installed_executable('piezo_bringup', 'run_graph'), os.X_OK)
    assert "DeclareLaunchArgument('stages', default_value='/x,/y'" in text
    # a name= on the Node would rename both nodes of the process (a global __node remap)
    assert 'name=' not in text.split('def _stages')[1].split('def generate')[0]


def test_ros_env_script_puts_the_jazzy_underlay_beside_the_workspace():
    """`source tools/ros_env.bash` in a clean shell finds std_msgs (from the venv) and our
    Setpoint.msg (from install/) by package, as `ros2 interface show` looks them up."""
    code = ('from ament_index_python.packages import get_package_share_directory as share\n'
            'import os\n'
            "print(os.path.isfile(os.path.join(share('std_msgs'), 'msg', 'Header.msg')),\n"
            "      os.path.isfile(os.path.join(share('piezo_interfaces'), 'msg', "
            "'Setpoint.msg')))")
    env = {'HOME': os.environ.get('HOME', '/root'), 'PATH': '/usr/bin:/bin'}
    out = subprocess.run(['bash', '-c', f'source {ROOT}/tools/ros_env.bash && python -c "$0"',
                          code], capture_output=True, text=True, env=env, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ['True', 'True'], out.stdout + out.stderr


def test_record_bag_closes_a_readable_bag_on_sigterm(tmp_path):
    """record_bag beside a running graph, stopped by SIGTERM (as a service manager stops
    it): the MCAP bag is closed whole, reads back with rosbags and holds what it counted."""
    import signal

    from piezo_common.ros.qos import DATA_QOS, STATE_QOS

    from graph_util import TopicWatch, stop_process
    from piezo_compensation.tools.bag_io import read_controller_state, topic_counts
    from piezo_interfaces.msg import ControllerState, Displacement
    graph = subprocess.Popen([installed_executable('piezo_bringup', 'run_graph')],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    watch = TopicWatch({'controller_state': (ControllerState, STATE_QOS),
                        'displacement': (Displacement, DATA_QOS)})
    bag = tmp_path / 'bag'
    try:
        rec = subprocess.Popen([installed_executable('piezo_bringup', 'record_bag'), '--out',
                                str(bag), '--progress-s', '0.2', 'controller_state',
                                'displacement'],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        # the recorder says when it has the first message of each topic (a subscriber
        # seen on the graph is not yet one the publisher sends to: a bag of 0 messages)...
        lines = []
        reader = threading.Thread(target=lambda: lines.extend(rec.stdout), daemon=True)
        reader.start()
        watch.wait(lambda: sum('first message received' in x for x in lines) == 2,
                   'record_bag to receive the first message of both topics')
        # ... and then that it wrote 200 of each (its own progress line: how many samples go
        # by on the graph meanwhile says nothing of how many a descheduled recorder took)
        watch.wait(lambda: any(_recorded_at_least(x, 200) for x in lines),
                   'record_bag to report 200 messages of each topic')
        rec.send_signal(signal.SIGTERM)
        rec.wait(timeout=30)
        reader.join(10)
        err = rec.stderr.read()
    finally:
        watch.close()
        stop_process(graph)
    assert rec.returncode == 0, err
    assert lines[-1].startswith(f'wrote {bag}: '), ''.join(lines) + err
    counts = topic_counts(bag)
    assert counts['/controller_state'] >= 200 and counts['/displacement'] >= 200, counts
    assert lines[-1] == (f"wrote {bag}: controller_state {counts['/controller_state']}, "
                         f"displacement {counts['/displacement']}\n"), lines[-1]
    s = read_controller_state(bag)
    assert len(s['sample_index']) == counts['/controller_state']


def _recorded_at_least(line: str, n: int) -> bool:
    """A record_bag progress line ('recorded topic k, topic k') with every k >= n."""
    if not line.startswith('recorded '):
        return False
    return all(int(part.rsplit(' ', 1)[1]) >= n for part in line[9:].split(', '))


if __name__ == '__main__':
    sys.exit(pytest.main([__file__, '-q']))


def test_the_operator_count_is_chosen_on_the_validation_record_not_on_sigma_h():
    """More operators lower sigma_h on the fit's own triangles; the count used is the one of
    lowest error on the validation record, among the fits increasing over the stroke."""
    from piezo_bringup.stage_identification import best_operator_count
    sweep = {10: {'sigma_h_pct': 0.79, 'monotonic_limit_um': 103.0, 'validation_erms_pct': 0.6},
             20: {'sigma_h_pct': 0.64, 'monotonic_limit_um': 85.0, 'validation_erms_pct': 0.9},
             30: {'sigma_h_pct': 0.58, 'monotonic_limit_um': 76.0, 'validation_erms_pct': 0.5}}
    assert best_operator_count(sweep, 75e-6) == 10       # 30 folds inside 0.95 * 76 um < 75 um
    assert best_operator_count(sweep, 70e-6) == 30
    del sweep[10]['validation_erms_pct'], sweep[20]['validation_erms_pct'], \
        sweep[30]['validation_erms_pct']
    assert best_operator_count(sweep, 75e-6) == 20       # no validation: sigma_h decides
