"""The package layers hold: what each package imports, from where, and that it says so.

Layers, lowest first: piezo_interfaces < piezo_common < piezo_compensation (core < ros,
tools, node) < piezo_stage_driver < piezo_runtime, piezo_sim < piezo_bringup; the driver
imports nothing of piezo_compensation, and piezo_runtime and piezo_sim nothing of each other.
No import runs upwards; the
numerical core never imports rclpy; starting the safety-critical driver never loads scipy or
python-control, nor does the common package; and every package.xml declares each dependency
its code imports.
"""

import ast
import os
import subprocess
import sys
import xml.etree.ElementTree as ET

import pytest

from conftest import ROOT

SRC = os.path.join(ROOT, 'src')
PACKAGES = ('piezo_common', 'piezo_compensation', 'piezo_sim', 'piezo_stage_driver',
            'piezo_runtime', 'piezo_bringup')
# Imported module -> the package.xml key that provides it: keys of the rosdep database for
# Jazzy (python-control and rosbags have only pip keys there: python3-control and
# python3-rosbags do not resolve).
ROSDEP = {'numpy': 'python3-numpy', 'scipy': 'python3-scipy', 'control': 'python-control-pip',
          'yaml': 'python3-yaml', 'rosbags': 'python3-rosbags-pip',
          'matplotlib': 'python3-matplotlib'}
HIGHER = {'piezo_common': {'piezo_compensation', 'piezo_sim', 'piezo_stage_driver',
                          'piezo_runtime', 'piezo_bringup'},
          'piezo_compensation': {'piezo_sim', 'piezo_stage_driver', 'piezo_runtime',
                                 'piezo_bringup'},
          # the driver and the controller are composed above both (piezo_runtime)
          'piezo_stage_driver': {'piezo_compensation', 'piezo_sim', 'piezo_runtime',
                                 'piezo_bringup'},
          'piezo_sim': {'piezo_runtime', 'piezo_bringup'},
          'piezo_runtime': {'piezo_sim', 'piezo_bringup'},
          'piezo_bringup': set()}


def _python_files(pkg, sub=''):
    top = os.path.join(SRC, pkg, pkg, sub)
    for d, _, files in os.walk(top):
        for f in files:
            if f.endswith('.py'):
                yield os.path.join(d, f)


def _launch_files(pkg):
    d = os.path.join(SRC, pkg, 'launch')
    return [os.path.join(d, f) for f in os.listdir(d)] if os.path.isdir(d) else []


def _imports(path):
    """Top-level module names imported by a file (absolute imports only)."""
    found = set()
    for node in ast.walk(ast.parse(open(path).read())):
        if isinstance(node, ast.Import):
            found |= {a.name.split('.')[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            found.add(node.module.split('.')[0])
    return found


def _declared(pkg):
    root = ET.parse(os.path.join(SRC, pkg, 'package.xml')).getroot()
    return {e.text for e in root if e.tag in ('depend', 'exec_depend', 'build_depend')}


STDLIB = set(sys.stdlib_module_names)


@pytest.mark.parametrize('pkg', PACKAGES)
def test_package_xml_declares_every_dependency_its_code_imports(pkg):
    files = list(_python_files(pkg)) + _launch_files(pkg)
    imported = set().union(*(_imports(f) for f in files)) - STDLIB - {pkg, 'setuptools'}
    needed = {ROSDEP.get(m, m) for m in imported}
    missing = needed - _declared(pkg)
    assert not missing, f'{pkg}/package.xml does not declare {sorted(missing)}'


@pytest.mark.parametrize('pkg', PACKAGES)
def test_no_import_runs_from_a_lower_package_to_a_higher_one(pkg):
    for f in _python_files(pkg):
        upward = _imports(f) & HIGHER[pkg]
        assert not upward, f'{os.path.relpath(f, SRC)} imports {sorted(upward)}'


def test_the_numerical_core_never_imports_rclpy_or_the_ros_layer():
    ros = {'rclpy', 'rcl_interfaces', 'piezo_interfaces', 'diagnostic_msgs', 'std_msgs'}
    for f in _python_files('piezo_compensation', 'core'):
        tree = ast.parse(open(f).read())
        assert not _imports(f) & ros, f
        relative_up = [n.module for n in ast.walk(tree)
                       if isinstance(n, ast.ImportFrom) and n.level >= 2]
        assert not relative_up, f'{f} imports {relative_up} from outside the core'


def _fresh_python(code: str) -> str:
    """What ``code`` prints in an interpreter of its own (nothing imported before it)."""
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    return out.stdout


def _loaded_among(modules, among) -> str:
    """Which top-level packages of ``among`` importing ``modules`` loads, comma-separated."""
    return _fresh_python(f'import sys, {", ".join(modules)}\n'
                         f"print(','.join(sorted({{m.split('.')[0] for m in sys.modules}} & "
                         f'{set(among)!r})))').strip()


HEAVY = ('scipy', 'control', 'matplotlib', 'rosbags')


@pytest.mark.parametrize('module', ['piezo_stage_driver.driver_node',
                                    'piezo_stage_driver.backends'])
def test_starting_the_driver_never_loads_scipy_or_python_control(module):
    """... nor the controller or the fast loop: those are composed with it from above
    (piezo_runtime, attached by run_hardware)."""
    loaded = _loaded_among([module], HEAVY + ('piezo_compensation', 'piezo_runtime'))
    assert loaded == '', f'{module} loaded {loaded}'



def test_the_common_package_loads_neither_scipy_nor_python_control():
    modules = sorted('piezo_common.' + os.path.relpath(f, os.path.join(SRC, 'piezo_common',
                                                                       'piezo_common'))
                     [:-3].replace(os.sep, '.').removesuffix('.__init__')
                     for f in _python_files('piezo_common'))
    loaded = _loaded_among(modules, HEAVY + ('piezo_compensation', 'piezo_sim',
                                             'piezo_stage_driver', 'piezo_runtime',
                                             'piezo_bringup'))
    assert len(modules) >= 8 and loaded == '', (modules, loaded)


def test_the_sim_backend_is_found_through_its_entry_point_and_loaded_only_when_asked():
    """The driver does not import piezo_sim: piezo_sim registers ``sim`` through the entry
    point group the driver reads, which imports it only when that backend is created."""
    code = ('import sys\n'
            'from piezo_stage_driver import backends\n'
            "print(backends.names(), 'piezo_sim' in sys.modules)\n"
            "b = backends.create('sim', {'rate_hz': 5000.0, 'dac.bits': 16, "
            "'dac.full_scale_v': 10.0, 'adc.bits': 16, 'adc.full_scale_v': 10.0, "
            "'amplifier.gain': 15.0, 'sensor.gain_m_per_v': 7.5e-6})\n"
            "print(type(b).__module__, 'piezo_sim' in sys.modules)")
    out = _fresh_python(code)
    assert out.splitlines() == ["['fake', 'iio', 'sim'] False",
                                       'piezo_sim.driver_backend True'], out


# The core's shape a newcomer reads: the loop short enough for one sitting, and no function
# longer than a screen except the per-sample steps, which stay flat for speed.
MAX_CONTROL_LOOP_LINES = 300
MAX_CORE_FUNCTION_LINES = 40
FLAT_FOR_SPEED = {'step'}


def test_the_control_loop_and_the_core_functions_are_short():
    core = list(_python_files('piezo_compensation', 'core'))
    loop = next(p for p in core if p.endswith('control_loop.py'))
    with open(loop) as f:
        assert len(f.read().splitlines()) <= MAX_CONTROL_LOOP_LINES
    long = []
    for path in core:
        with open(path) as f:
            tree = ast.parse(f.read())
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) \
                    and node.name not in FLAT_FOR_SPEED:
                n = node.end_lineno - node.lineno + 1
                if n > MAX_CORE_FUNCTION_LINES:
                    long.append(f'{os.path.basename(path)}:{node.name} {n} lines')
    assert not long, long
