"""Test set-up: an isolated DDS domain on localhost, and helpers for graph tests."""

import os
import random
import sys

import pytest

# A domain of our own so parallel runs on one machine (or a user's graph) never cross-talk:
# 1..70, below the soaks' 77 and 78 (a test run that drew 77 once sent its lifecycle
# requests to a running soak's driver: both failed) and above a user's default 0.
os.environ.setdefault('ROS_DOMAIN_ID', str(random.Random(os.getpid()).randint(1, 70)))
# The graph on this host over loopback UDP (piezo_bringup.discovery), unless the shell chose.
from piezo_bringup.discovery import default_discovery  # noqa: E402

default_discovery()

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
INSTALL = os.path.join(ROOT, 'install')


def installed_executable(pkg, exe):
    """Where `ros2 run pkg exe` looks: install/<pkg>/lib/<pkg>/<exe>."""
    return os.path.join(INSTALL, pkg, 'lib', pkg, exe)


@pytest.fixture
def rclpy_context():
    import rclpy
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    yield ctx
    try:
        rclpy.shutdown(context=ctx)
    except Exception:  # noqa: BLE001 - already shut down by the test
        pass


@pytest.fixture
def graph(rclpy_context):
    """sim + compensation + probe in one process, running (100 samples seen)."""
    from graph_util import Graph
    g = Graph(rclpy_context)
    assert g.spin_until(lambda: len(g.states) > 100)
    yield g
    g.close()


def spin_until(executor, predicate, timeout_s=20.0):
    from piezo_common.ros.runner import spin_until as _spin_until
    return _spin_until(executor, predicate, timeout_s)


sys.path.insert(0, os.path.dirname(__file__))
