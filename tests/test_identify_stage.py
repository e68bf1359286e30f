"""identify_stage as a user runs it: its own process, against a graph in another process under
a namespace, at a rate other than the main job's (2 kHz: the 1.88 kHz resonance aliases and the
notch has to stay off or move), then ``ros2 param load`` of what it wrote."""

import json
import os
import signal
import subprocess

import pytest
import rclpy
import yaml
from rcl_interfaces.srv import GetParameters
from rclpy.experimental import EventsExecutor
from rclpy.parameter_client import AsyncParameterClient

from conftest import INSTALL, installed_executable, spin_until
from graph_util import stop_process
from piezo_bringup.graph_client import GraphClient, python_value
from piezo_bringup.identify_stage import TOUCHED
from piezo_compensation.tools.param_files import read_parameter_file

RATE = 2000.0
NS = '/x'
QUICK = ['--triangle-hz', '5', '--noise-s', '1']


@pytest.fixture(scope='module')
def stage_graph():
    p = subprocess.Popen([installed_executable('piezo_bringup', 'run_graph'), '--namespace', NS,
                          '--ros-args', '-p', f'rate_hz:={RATE:g}', '-p', 'notch.f0_hz:=400.0'],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    yield p
    stop_process(p)


def identify(out, *args, timeout=300):
    r = subprocess.run([installed_executable('piezo_bringup', 'identify_stage'), '--out',
                        str(out), *args], capture_output=True, text=True, timeout=timeout)
    return r


def get_params(ctx, names):
    node = rclpy.create_node('param_probe', context=ctx)
    ex = EventsExecutor(context=ctx)
    ex.add_node(node)
    try:
        cli = node.create_client(GetParameters, f'{NS}/compensation/get_parameters')
        assert cli.wait_for_service(timeout_sec=20)
        fut = cli.call_async(GetParameters.Request(names=list(names)))
        assert spin_until(ex, fut.done, 20)
        return {n: python_value(v) for n, v in zip(names, fut.result().values)}
    finally:
        ex.remove_node(node)
        node.destroy_node()


def test_without_load_the_node_keeps_its_parameters(stage_graph, rclpy_context, tmp_path):
    before = get_params(rclpy_context, TOUCHED)
    r = identify(tmp_path, '--namespace', NS, '--hysteresis-model', 'modified_pi',
                 '--compare-methods', *QUICK)
    assert r.returncode == 0, r.stderr
    assert 'parameters are as they were' in r.stderr
    assert get_params(rclpy_context, TOUCHED) == before
    summary = json.loads((tmp_path / 'identification.json').read_text())
    assert summary['hysteresis_model'] == 'modified_pi'
    assert set(summary['hysteresis']) == {'lsq', 'pso'}      # the comparison asked for
    assert len(read_parameter_file(tmp_path / 'stage.yaml')['hysteresis.weights']) == 10
    assert summary['rate_hz'] == RATE and summary['namespace'] == NS
    assert 'verify' not in summary
    for bag in ('hysteresis_identification', 'vibration_identification'):
        assert (tmp_path / 'bags' / bag / 'metadata.yaml').exists()


def test_load_then_ros2_param_load_of_stage_yaml(stage_graph, rclpy_context, tmp_path):
    r = identify(tmp_path, '--namespace', NS, '--load', *QUICK)
    assert r.returncode == 0, r.stderr
    for step in ('1/3 open-loop triangles', '2/3 white noise', '3/3 notch and PI design',
                 'wrote', 'loaded;'):
        assert step in r.stdout
    values = read_parameter_file(tmp_path / 'stage.yaml')
    # the default inverse: the generalised P-I of 16 operators (eq. 2 on request: above)
    assert len(values['hysteresis.weights']) == 16
    assert values['hysteresis.input_map'] != [0.0, 0.0]
    assert values['pi.kp'] > 0 and values['pi.ki'] > 0
    if values['notch.enabled']:
        assert values['notch.f0_hz'] < 0.45 * RATE
    summary = json.loads((tmp_path / 'identification.json').read_text())
    lo, hi = summary['stroke_m']
    assert 40e-6 < hi - lo < 80e-6                       # 0-130 V on the 75 um stage
    assert summary['hysteresis']['lsq']['sigma_h_pct'] < 2.0
    v = summary['verify']
    # 2 kHz on the simulator: 13.9-15.3 % measured; a stage that never moves gives ~35 %,
    # one that only follows the DC offset ~70 %
    assert v['frequency_hz'] == 10.0 and 5.0 < v['erms_pct'] < 20.0, v
    # the 1.88 kHz resonance aliases to ~120 Hz at 2 kHz (no anti-alias filter in the sim)
    modes = [r['f_hz'] for r in summary['vibration']['resonances']]
    assert any(80.0 < f < 160.0 for f in modes), modes
    assert summary['design']['s_at_1hz_max'] <= 0.1, summary['design']
    # --load put stage.yaml into the running node
    now = get_params(rclpy_context, list(values))
    for k, want in values.items():
        assert now[k] == pytest.approx(want, rel=1e-12), k
    # what `ros2 param load /x/compensation stage.yaml` does (rclpy's own parameter client)
    node = rclpy.create_node('loader', context=rclpy_context)
    ex = EventsExecutor(context=rclpy_context)
    ex.add_node(node)
    try:
        client = AsyncParameterClient(node, f'{NS}/compensation')
        assert client.wait_for_services(timeout_sec=20)
        fut = client.load_parameter_file(str(tmp_path / 'stage.yaml'))
        assert spin_until(ex, fut.done, 20)
        results = fut.result().results
        assert len(results) == len(values) and all(x.successful for x in results)
    finally:
        ex.remove_node(node)
        node.destroy_node()


def test_the_generalised_model_through_the_graph(stage_graph, rclpy_context, tmp_path):
    """--hysteresis-model generalised: minor loops after the triangles, the input map chosen
    by the selection loops and loaded into the node; the held-out loops say it predicts
    better than eq. 2 on the same record."""
    r = identify(tmp_path, '--namespace', NS, '--hysteresis-model', 'generalised', '--load',
                 *QUICK)
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads((tmp_path / 'identification.json').read_text())
    assert summary['hysteresis_model'] == 'generalised'
    ml = summary['hysteresis_minor_loops']
    vp = ml['minor_loop_validation_pct']
    assert vp['generalised'] < vp['modified_pi'], ml
    assert ml['input_map'] != [0.0, 0.0], ml
    written = read_parameter_file(str(tmp_path / 'stage.yaml'))['hysteresis.input_map']
    assert list(written) == ml['input_map']
    assert get_params(rclpy_context, ['hysteresis.input_map'])['hysteresis.input_map'] == \
        pytest.approx(ml['input_map'])
    assert 'held-out minor loops' in r.stdout + r.stderr


@pytest.mark.parametrize('signum', [signal.SIGTERM, signal.SIGINT])
# Not '3/3 notch and PI' (another minute of test): a signal there takes the same path, the
# flag read at the next wait of the client.
@pytest.mark.parametrize('step', ['1/3 open-loop', '2/3 white noise'])
def test_a_signal_at_any_step_puts_the_parameters_back(stage_graph, rclpy_context, tmp_path,
                                                       step, signum):
    """SIGTERM (a service manager) or SIGINT (Ctrl-C) while a step runs: the run is stopped
    and every parameter identify_stage changed is as it was."""
    if signum == signal.SIGINT and step != '2/3 white noise':
        pytest.skip('Ctrl-C once, in the middle step: the path is the same as SIGTERM')
    before = get_params(rclpy_context, TOUCHED)
    p = subprocess.Popen([installed_executable('piezo_bringup', 'identify_stage'), '--out',
                          str(tmp_path), '--namespace', NS, '--load', *QUICK],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen = []
    for line in p.stdout:                  # until the step has started
        seen.append(line)
        if step in line:
            break
    assert step in ''.join(seen), ''.join(seen) + p.stderr.read()
    p.send_signal(signum)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    assert 'interrupted' in err and "the node's parameters are as they were" in err, err
    assert get_params(rclpy_context, TOUCHED) == before


def test_a_stop_flag_interrupts_the_next_wait_once(tmp_path):
    """The signal handler only sets the flag; the client's next wait raises KeyboardInterrupt
    from Python code (never inside rclpy's C code, where it became a TypeError), and the
    waits of the clean-up after it run on."""
    rclpy.init()
    c = GraphClient(str(tmp_path), '/nobody', node_name='stop_probe', stopped=lambda: True)
    try:
        with pytest.raises(KeyboardInterrupt):
            c.spin_until(lambda: False, 5.0)
        with pytest.raises(TimeoutError):
            c.spin_until(lambda: False, 0.2)
    finally:
        c.close()
        rclpy.shutdown()


def test_no_graph_is_one_clear_line(tmp_path):
    r = identify(tmp_path, '--namespace', '/nobody', '--timeout-s', '2', timeout=60)
    assert r.returncode == 1
    assert 'not available' in r.stderr and 'Traceback' not in r.stderr
    r = identify(tmp_path, '--noise-s', '-1', timeout=60)
    assert r.returncode == 2 and '--noise-s must be a positive number' in r.stderr


def test_the_graph_survived(stage_graph):
    assert stage_graph.poll() is None, 'run_graph died during identification'
    assert os.path.exists(installed_executable('piezo_bringup', 'identify_stage'))


def test_identify_stage_through_the_hardware_default(tmp_path, rclpy_context):
    """The path a real stage runs on: run_hardware on hardware.yaml (the fast loop in its
    process) with the simulated plant in the loop, identify_stage --load in another process,
    as a user runs them; every step completes and the loaded stage tracks."""
    hw_yaml = os.path.join(INSTALL, 'piezo_bringup', 'share', 'piezo_bringup', 'config',
                           'hardware.yaml')
    hw = subprocess.Popen([installed_executable('piezo_bringup', 'run_hardware'),
                           '--params-file', hw_yaml, '--namespace', '/hw', '-p',
                           'backend:=sim'], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                          text=True)
    try:
        r = identify(tmp_path / 'stage', '--namespace', '/hw', '--load', *QUICK, timeout=600)
        log = ''
        if r.returncode != 0:
            stop_process(hw)
            log = hw.stdout.read()[-3000:]
        assert r.returncode == 0, r.stdout + r.stderr + log
        summary = json.loads((tmp_path / 'stage' / 'identification.json').read_text())
        with open(hw_yaml) as f:
            hw_rate = yaml.safe_load(f)['/**/driver']['ros__parameters']['rate_hz']
        assert summary['rate_hz'] == hw_rate, 'identified at the rate of hardware.yaml'
        assert summary['hysteresis']['lsq']['sigma_h_pct'] < 2.0
        modes = [m['f_hz'] for m in summary['vibration']['resonances']]
        assert any(1700.0 < f < 2100.0 for f in modes), modes    # the 1.88 kHz resonance
        assert 0.0 < summary['verify']['erms_pct'] < 10.0, summary['verify']
    finally:
        assert stop_process(hw) == 0
