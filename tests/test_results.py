"""The main job's typed result tree (``experiments.Results``): evaluated from recorded runs,
written to report.json and read back unchanged, which is how report.md and the summary read
it. Synthetic runs with a known error per gain set, so every figure is known in advance."""

import json
import math

import numpy as np
import pytest

from piezo_bringup.experiments import (
    FIRST_SIGHT,
    TRACKING,
    LearningResult,
    Results,
    TrajectoryResult,
    evaluate,
    paper_experiments,
)

# relative error of each gain set's run: two_dof_best the best of the first-sight sets
ERROR = {'open_loop_linear': 0.1, 'feedforward': 0.02, 'without_vc': 0.01, 'with_vc': 0.008,
         'two_dof': 0.004, 'two_dof_best': 0.002, 'paper_gains_without_vc': 0.03,
         'paper_gains_with_vc': 0.02, 'learned': 0.001}
RATE_HZ = 20000.0


def _run(x):
    n = max(int(round(float(x.trajectory['duration_s']) * RATE_HZ)), 40)
    t = np.arange(n) / RATE_HZ
    f = float(x.trajectory.get('frequency_hz', 100.0))
    if x.trajectory['kind'] == 'steps':      # levels reached with a 0.2 ms time constant
        levels = np.asarray(x.trajectory['levels'])
        ref = levels[np.minimum(t // float(x.trajectory['step_period_s']), len(levels) - 1)
                     .astype(int)]
        meas = np.empty_like(ref)
        meas[0], a = ref[0], 1 - np.exp(-1 / (RATE_HZ * 0.2e-3))
        for k in range(1, n):
            meas[k] = meas[k - 1] + a * (ref[k - 1] - meas[k - 1])
        return {'t': t, 'reference_m': ref, 'measured_m': meas, 'voltage_v': ref * 2e6}
    ref = 37.5e-6 + 30e-6 * np.sin(2 * np.pi * f * t)
    meas = ref + ERROR[x.gains] * 30e-6 * np.sin(2 * np.pi * 7 * f * t)
    return {'t': t, 'reference_m': ref, 'measured_m': meas, 'voltage_v': ref / 75e-6 * 150}


@pytest.fixture(scope='module')
def results():
    table = paper_experiments(quick=True)
    runs = {x.name: _run(x) for x in table}
    return evaluate(table, runs, runs['fig8_open_loop'])


def test_every_trajectory_holds_every_gain_set_and_its_best_first_sight(results):
    assert list(results.sine) == ['1', '10', '50', '100']
    for r in [*results.sine.values(), results.triangle_50hz]:
        for g in (*TRACKING, 'learned'):
            assert r.erms_pct(g) > 0
        assert r.best_first_sight_mode == 'two_dof_best'
        assert r.best_first_sight_erms_pct == r.two_dof_best_erms_pct
        assert r.best_first_sight_erms_pct == min(r.erms_pct(g) for g in FIRST_SIGHT)
        assert r.learned_erms_pct < r.best_first_sight_erms_pct < r.with_vc_erms_pct


def test_learning_runs_sit_beside_their_trajectorys_first_sight(results):
    assert set(results.learning) == {f'sine_{f}hz_learned' for f in (1, 10, 50, 100)} | {
        'fig15_triangle_learned'}
    lr = results.learning['sine_50hz_learned']
    assert lr.first_sight_erms_pct == results.sine['50'].best_first_sight_erms_pct
    assert lr.worst_period_erms_pct == max(lr.erms_pct_per_period)
    assert lr.worst_period_over_first_sight == pytest.approx(
        lr.worst_period_erms_pct / lr.first_sight_erms_pct)
    assert len(lr.erms_pct_per_period) == results.sine['50'].learned_periods


def test_report_json_round_trip_is_exact(results):
    text = json.dumps(results.as_json())
    back = Results.from_json(json.loads(text))
    assert back == results
    assert 0.3 < back.step.rise_time_ms < 0.6         # 2.2 time constants
    assert all(math.isfinite(v) for v in [*back.sine['100'].__dict__.values(),
                                          *back.step.__dict__.values()]
               if isinstance(v, float))


def test_a_missing_or_unknown_gain_set_is_an_error_not_a_gap():
    erms = {g: 0.1 for g in (*TRACKING, 'learned')}
    TrajectoryResult.of_runs(erms, 3)
    with pytest.raises(KeyError):
        TrajectoryResult.of_runs({k: v for k, v in erms.items() if k != 'with_vc'}, 3)
    with pytest.raises(TypeError):
        TrajectoryResult.of_runs(dict(erms, typo_gains=0.1), 3)
    with pytest.raises(TypeError):
        TrajectoryResult.of_runs({k: v for k, v in erms.items() if k != 'learned'}, 3)


def test_learning_result_beside_first_sight():
    lr = LearningResult.beside([0.2, 0.1, 0.05], 0.25)
    assert (lr.worst_period_erms_pct, lr.worst_period_over_first_sight) == (0.2, 0.8)
