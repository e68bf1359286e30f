"""A two-axis stage as a user runs it: ``run_graph --axes x,y`` in a process of its own,
``identify_coupling`` and ``stage_scan`` as other processes talking to it through its
services and topics (the installed executables ``ros2 run`` starts)."""

import subprocess

import pytest

from conftest import installed_executable
from graph_util import stop_process
from piezo_compensation.tools.param_files import read_parameter_file


@pytest.fixture
def xy_stage():
    p = subprocess.Popen([installed_executable('piezo_bringup', 'run_graph'), '--axes', 'x,y'],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    yield p
    stop_process(p)


def _run(exe, *args, timeout_s=300):
    r = subprocess.run([installed_executable('piezo_bringup', exe), *args],
                       capture_output=True, text=True, timeout=timeout_s)
    return r.returncode, r.stdout + r.stderr


def test_the_coupling_identified_through_the_stage_and_a_decoupled_raster(xy_stage, tmp_path):
    out = tmp_path / 'coupling.yaml'
    code, text = _run('identify_coupling', '--noise-s', '1', '--load', '--out', str(out))
    assert code == 0, text[-3000:]
    assert 'loaded into /stage/compensation coupling.static' in text
    m = read_parameter_file(str(out))['coupling.static']
    # config/xy_stage_sim.yaml: x sees 1.5 % of y, y sees 2.2 % of x
    assert m[0] == 1.0 and m[3] == 1.0
    assert m[1] == pytest.approx(0.015, rel=0.1) and m[2] == pytest.approx(0.022, rel=0.1)
    code, text = _run('stage_scan', 'raster', '--fast', 'x', '--slow', 'y', '--span-um', '10',
                      '10', '--lines', '4', '--line-rate-hz', '100', '--decoupling')
    # the stage runs on the node defaults here (no 2-DOF): the decoupling is refused, by name
    assert code == 1 and 'two_dof.enabled' in text, text[-3000:]
    # and so in a learning scan, where it acts on the periods the axes learn
    code, text = _run('stage_scan', 'lissajous', '--axes', 'x', 'y', '--span-um', '10', '10',
                      '--frequency-hz', '50', '40', '--periods', '2', '--learn', '--decoupling')
    assert code == 1 and 'two_dof.enabled' in text, text[-3000:]
    code, text = _run('stage_scan', 'raster', '--fast', 'x', '--slow', 'q', '--span-um', '10',
                      '10', '--lines', '4', '--line-rate-hz', '100')
    assert code == 1 and "unknown axis 'q'" in text, text[-3000:]
    code, text = _run('stage_scan', 'lissajous', '--axes', 'x', 'y', '--span-um', '10', '10',
                      '--frequency-hz', '50', '40', '--periods', '2', '--out',
                      str(tmp_path / 'scan'))
    assert code == 0, text[-3000:]
    assert 'lissajous on x, y: 4000 samples from' in text
    assert 'axis x: e_rms' in text and 'axis y: e_rms' in text
    assert (tmp_path / 'scan' / 'metadata.yaml').exists()
