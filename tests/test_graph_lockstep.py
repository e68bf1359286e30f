"""Lockstep sim + compensation through the graph equals the offline core + plant run."""

import numpy as np
import pytest

from graph_util import Graph
from piezo_compensation.chain import CompensationChain
from piezo_compensation.parameters import config_from_values, default_values
from piezo_compensation.trajectories import generate
from piezo_sim.offline import run_closed_loop
from piezo_sim.plant import PiezoStagePlant, PlantParams

N = 10_000


@pytest.fixture
def graph(rclpy_context):
    g = Graph(rclpy_context, sim=False)
    yield g
    g.close()


def test_graph_equals_offline_over_10000_samples(graph):
    ref = generate('multi_amplitude', 20000.0, N / 20000.0, 20e-6, 30e-6, 10.0)
    # the run is queued before the sim exists, so it starts at sample 0 exactly
    resp = graph.start_trajectory(kind='table', samples=ref.tolist())
    assert resp.success and resp.start_sample_index == 0, resp.message
    graph.start_sim()
    assert graph.spin_until(lambda: len(graph.states) >= N, 120), len(graph.states)
    got = graph.states[:N]
    ks = np.array([s.sample_index for s in got])
    assert np.array_equal(ks, np.arange(N)), 'a sample was lost, doubled or reordered'
    chain = CompensationChain(config_from_values(default_values()))
    off = run_closed_loop(PiezoStagePlant(PlantParams()), chain, references_m=ref)
    meas = np.array([s.measured_m for s in got])
    volt = np.array([s.voltage_v for s in got])
    refs = np.array([s.reference_m for s in got])
    print(f'max |graph - offline|: position {np.max(np.abs(meas - off.measured_m)):.3g} m, '
          f'voltage {np.max(np.abs(volt - off.voltage_v)):.3g} V')
    assert np.max(np.abs(meas - off.measured_m)) <= 1e-9 * 1e-6   # 1e-9 of a micrometre
    assert np.max(np.abs(volt - off.voltage_v)) <= 1e-9
    assert np.max(np.abs(refs - off.reference_m)) == 0.0
    assert graph.sim.missed_commands == 0 and graph.sim.stale_commands == 0
