"""Graph test with real processes: sim_node and compensation_node started as `ros2 run`
would start them (installed executables), a test node exchanging real messages with both,
and the compensation node's standard ~/set_parameters service."""

import os
import subprocess
import time

import pytest
import rclpy
from piezo_common.ros.qos import DATA_QOS, STATE_QOS
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.experimental import EventsExecutor

from conftest import installed_executable, spin_until
from graph_util import stop_process
from piezo_interfaces.msg import CommandVoltage, ControllerState, Displacement, Setpoint


@pytest.fixture
def graph_processes():
    procs = []
    for pkg, exe in (('piezo_sim', 'sim_node'), ('piezo_compensation', 'compensation_node')):
        path = installed_executable(pkg, exe)
        assert os.access(path, os.X_OK), f'{path} is not where ros2 run looks'
        # a 2 s stream watchdog: this test is about messages, and a shared machine can stall a
        # process for longer than the 0.2 s default (the watchdog has tests of its own)
        procs.append(subprocess.Popen([path, '--ros-args', '-p', 'use_sim_time:=true',
                                       '-p', 'watchdog.timeout_s:=2.0'],
                                      stdout=subprocess.PIPE, stderr=subprocess.STDOUT))
    yield procs
    for p in procs:
        stop_process(p)


def _double(name, value):
    return Parameter(name=name, value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE,
                                                     double_value=value))


def test_two_processes_exchange_all_four_messages_and_set_parameters(graph_processes,
                                                                     rclpy_context):
    node = rclpy.create_node('graph_probe', context=rclpy_context)
    ex = EventsExecutor(context=rclpy_context)
    ex.add_node(node)
    got = {'disp': [], 'cmd': [], 'state': []}
    node.create_subscription(Displacement, 'displacement', got['disp'].append, DATA_QOS)
    node.create_subscription(CommandVoltage, 'command_voltage', got['cmd'].append, DATA_QOS)
    node.create_subscription(ControllerState, 'controller_state', got['state'].append,
                             STATE_QOS)
    pub = node.create_publisher(Setpoint, 'setpoint', DATA_QOS)
    # all three subscriptions matched and receiving (discovery completes per topic)
    assert spin_until(ex, lambda: all(len(v) > 200 for v in got.values()), 30), \
        f'graph did not start: received {[(k, len(v)) for k, v in got.items()]}'
    # Setpoint (test -> compensation): a zero stamp is the `ros2 topic pub` default
    target = 20e-6
    t0 = time.monotonic()
    while time.monotonic() - t0 < 20:
        pub.publish(Setpoint(position_m=target))
        spin_until(ex, lambda: False, 0.2)
        if got['state'] and got['state'][-1].reference_m == target:
            break
    s = got['state'][-1]
    assert s.reference_m == target
    # Displacement (sim -> compensation) and CommandVoltage (compensation -> sim):
    # the command for sample k carries sample k's stamp and index
    by_k = {d.sample_index: d for d in got['disp']}
    matched = [c for c in got['cmd'] if c.sample_index in by_k]
    assert len(matched) > 100
    c = matched[-1]
    assert by_k[c.sample_index].header.stamp == c.header.stamp
    assert 0.0 <= c.voltage_v <= 150.0
    stamps = [d.header.stamp.sec * 10**9 + d.header.stamp.nanosec for d in got['disp']]
    assert stamps[-1] > stamps[0]
    # ControllerState agrees with the messages it was computed from
    # (the last command may arrive before its state message: compare on a sample seen in all)
    states = {x.sample_index: x for x in got['state']}
    both = [m for m in matched if m.sample_index in states]
    assert len(both) > 100
    c = both[-1]
    k = c.sample_index
    assert states[k].measured_m == by_k[k].position_m
    assert states[k].voltage_v == c.voltage_v
    # the loop tracks the setpoint
    assert spin_until(ex, lambda: abs(got['state'][-1].measured_m - target) < 0.01 * target,
                      30)
    # ~/set_parameters: one accepted, one refused with a reason
    cli = node.create_client(SetParameters, '/compensation/set_parameters')
    assert cli.wait_for_service(timeout_sec=10)
    fut = cli.call_async(SetParameters.Request(parameters=[_double('pi.ki', 150.0),
                                                           _double('pi.kp', -1.0)]))
    assert spin_until(ex, fut.done, 10)
    ok, bad = fut.result().results
    assert ok.successful and not bad.successful and 'pi.kp' in bad.reason
    get = node.create_client(GetParameters, '/compensation/get_parameters')
    assert get.wait_for_service(timeout_sec=10)
    fut = get.call_async(GetParameters.Request(names=['pi.ki', 'pi.kp']))
    assert spin_until(ex, fut.done, 10)
    ki, kp = fut.result().values
    assert ki.double_value == 150.0 and kp.double_value == 0.1
    ex.remove_node(node)
    node.destroy_node()


def _state(period_line):
    """The state of a learn_scan period line (after its e_rms in %)."""
    return period_line.split(' %', 1)[1].strip()


def test_learn_scan_runs_a_learning_scan_on_the_process_graph_and_keeps_its_table(
        graph_processes, tmp_path):
    """learn_scan (installed, a third process) asks for a learning run, prints every period
    the node reports on ~/learning, saves the table; a second scan loads and starts from it."""
    exe = installed_executable('piezo_bringup', 'learn_scan')
    tables = tmp_path / 'learned.json'
    cmd = [exe, '--frequency-hz', '100', '--amplitude-m', '10e-6', '--periods', '4',
           '--tables', str(tables)]
    first = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert first.returncode == 0, first.stdout + first.stderr
    lines = [x for x in first.stdout.splitlines() if x.startswith('period')]
    assert [int(x.split()[1]) for x in lines] == [0, 1, 2, 3], first.stdout
    # period 1 learns; the periods after an update settle where the loop's answer to a new
    # table outlasts 2 % of the period (docs/design.md §8), as here
    # (a state may add that the table sits at its bound: this untuned stage's does)
    assert _state(lines[1]).startswith('learning') and tables.exists(), first.stdout
    assert all(_state(x).startswith(('learning', 'settling')) for x in lines[2:]), first.stdout
    assert '1 learned tables saved' in first.stdout
    second = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert second.returncode == 0, second.stdout + second.stderr
    assert '1 learned tables loaded' in second.stdout
    assert 'from a table learned over 4 periods' in second.stdout
    bad = subprocess.run([exe, '--frequency-hz', '7', '--periods', '2'], capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode == 1 and 'whole number of samples' in bad.stdout


def test_learn_scan_learns_a_users_own_period_from_a_file(graph_processes, tmp_path):
    """--waveform: one period of the user's trajectory (metres, one sample per loop period),
    as text or .npy, repeated and learned; a file that is not a period is one clear line."""
    import numpy as np
    exe = installed_executable('piezo_bringup', 'learn_scan')
    n = 500                                         # 40 Hz at the node's 20 kHz
    ph = np.arange(n) / n
    line = 37.5e-6 + 10e-6 * np.where(ph < 0.8, ph / 0.8, (1 - ph) / 0.2) - 5e-6  # a scan line
    csv = tmp_path / 'line.csv'
    csv.write_text(','.join(repr(float(x)) for x in line))
    np.save(tmp_path / 'line.npy', line)
    for path in (csv, tmp_path / 'line.npy'):
        r = subprocess.run([exe, '--waveform', str(path), '--periods', '3'],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stdout + r.stderr
        periods = [x for x in r.stdout.splitlines() if x.startswith('period')]
        assert [int(x.split()[1]) for x in periods] == [0, 1, 2], r.stdout
        # period 1 learns, period 2 settles after that update (docs/design.md §8)
        assert _state(periods[1]).startswith('learning') and 'e_rms first' in r.stdout, r.stdout
        assert _state(periods[2]).startswith(('learning', 'settling')), r.stdout
    (tmp_path / 'short.csv').write_text('1e-6, 2e-6, nan')
    bad = subprocess.run([exe, '--waveform', str(tmp_path / 'short.csv')],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and 'at least 8' in bad.stderr, bad.stderr
