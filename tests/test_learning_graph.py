"""Learning through the graph: a learning run of the lockstep graph equals the offline loop,
``~/learning`` reports every period, and the table services save and load the store."""

import numpy as np
from piezo_common.ros.qos import STATE_QOS
from rclpy.parameter import Parameter

from graph_util import Graph
from piezo_compensation.core import feedforward as ffm
from piezo_compensation.core.control_loop import ControlLoop, TrajectorySpec
from piezo_compensation.core.models import paper_model
from piezo_compensation.core.parameters import default_values, settings_from_values
from piezo_interfaces.msg import LearningPeriod
from piezo_interfaces.srv import LearningTables
from piezo_sim.offline import OfflineStage
from piezo_sim.plant import PiezoStagePlant, PlantParams

RATE = 20000.0
PERIODS, N_PERIOD = 6, 200          # 100 Hz


def _overrides():
    taps = ffm.design_inverse_fir(paper_model(), RATE, preview_samples=80, cutoff_hz=1000.0,
                                  stop_hz=1500.0).taps
    return {'pi.kp': 0.175, 'pi.ki': 1000.0, 'notch.enabled': True, 'notch.zeta1': 0.0426,
            'two_dof.enabled': True, 'two_dof.fir_taps': list(taps),
            'learning.cutoff_hz': 1400.0}


def test_a_learning_run_through_the_graph_equals_the_offline_loop(rclpy_context, tmp_path):
    overrides = _overrides()
    graph = Graph(rclpy_context, sim=False)
    reports = []
    graph.probe.create_subscription(LearningPeriod, '/compensation/learning', reports.append,
                                    STATE_QOS)
    traj = dict(kind='sine', amplitude=20e-6, offset=37.5e-6, frequency_hz=100.0)
    try:
        results = graph.comp.set_parameters(
            [Parameter(k, value=v) for k, v in overrides.items()])
        assert all(r.successful for r in results), [r.reason for r in results]
        resp = graph.start_trajectory(learn=True, periods=PERIODS, **traj)
        assert resp.success and resp.start_sample_index == 0, resp.message
        assert resp.n_samples == PERIODS * N_PERIOD and 'learning over 6 periods' in resp.message
        graph.start_sim()
        n = PERIODS * N_PERIOD
        assert graph.spin_until(lambda: len(graph.states) >= n + 5 and len(reports) >= PERIODS,
                                60), (len(graph.states), len(reports))
        path = str(tmp_path / 'stage_learned.json')
        saved = graph.call(LearningTables, '/compensation/save_learning_tables',
                           LearningTables.Request(path=path))
        loaded = graph.call(LearningTables, '/compensation/load_learning_tables',
                            LearningTables.Request(path=path))
        missing = graph.call(LearningTables, '/compensation/load_learning_tables',
                             LearningTables.Request(path=str(tmp_path / 'none.json')))
        got = graph.states[:n]
    finally:
        graph.close()
    assert saved.success and saved.tables == 1, saved.message
    assert loaded.success and loaded.tables == 1, loaded.message
    assert not missing.success and 'none.json' in missing.message

    values = default_values()
    values.update(overrides)
    stage = OfflineStage(PiezoStagePlant(PlantParams()), ControlLoop(settings_from_values(values)))
    off = stage.run_trajectory(TrajectorySpec(**traj), learn=True, periods=PERIODS)
    assert np.array_equal([s.sample_index for s in got], np.arange(n))
    assert np.max(np.abs(np.array([s.voltage_v for s in got]) - off.voltage_v)) <= 1e-9
    assert np.max(np.abs(np.array([s.reference_m for s in got]) - off.reference_m)) == 0.0
    learned = np.array([s.learned_m for s in got])
    assert np.all(learned[:2 * N_PERIOD] == 0.0) and np.ptp(learned[-N_PERIOD:]) > 1e-8, \
        'periods 0 and 1 play the empty table, later ones the learned correction'
    # every period reported, the same figures as offline
    assert [r.period for r in reports] == list(range(PERIODS))
    np.testing.assert_allclose([r.erms_m for r in reports],
                               [r.erms_m for r in stage.learning_reports], rtol=1e-6)
    assert reports[-1].erms_pct < 0.5 * reports[1].erms_pct
