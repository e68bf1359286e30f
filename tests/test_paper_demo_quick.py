"""The main job, short records: every report key, finite plausible numbers, bags that read
back with rosbags holding the topics and message counts the report says."""

import json
import math
import os
import subprocess
import sys

import pytest

from piezo_bringup.experiments import (
    FIRST_SIGHT,
    QUICK_LEARNED_PERIODS,
    TRACKING,
    paper_experiments,
)
from piezo_compensation.core.metrics import e_rms_pct
from piezo_compensation.tools.bag_io import read_controller_state, topic_counts

KEYS = {
    'identification': {'hysteresis': ['method', 'n_operators', 'sigma_h_pct', 'e_maxh_pct',
                                      'fit_s', 'pso'],
                       'vibration': ['resonances', 'fit_error_pct']},
    'design': {'notch': ['f0_hz', 'zeta1', 'zeta2'],
               'gain_margin_db': ['plant', 'plant_with_notch'],
               'without_notch': ['kp', 'ki', 'gain_margin_db', 'phase_margin_deg',
                                 'bandwidth_hz'],
               'with_notch': ['kp', 'ki', 'gain_margin_db', 'phase_margin_deg',
                              'bandwidth_hz'],
               'best': ['structure', 'kp', 'ki', 'gain_margin_db', 'phase_margin_deg',
                        'tracking_bandwidth_hz', 'lead_enabled', 'lead', 'lag_enabled', 'lag',
                        'candidates']},
    'hysteresis': ['open_loop_emhe_pct', 'feedforward_emhe_pct', 'feedback_emhe_pct',
                   'feedback_erms_pct'],
    'step': ['rise_time_ms', 'settling_time_ms', 'steady_state_error_pct'],
    'loop': ['steps', 'wall_s', 'steps_per_s', 'missed_steps'],
}


@pytest.fixture(scope='module')
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp('results')
    subprocess.run([sys.executable, '-m', 'piezo_bringup.paper_demo', '--out', str(out),
                    '--quick'], check=True, timeout=600)
    with open(out / 'report.json') as f:
        return out, json.load(f)


def _finite(x):
    if isinstance(x, dict):
        return all(_finite(v) for v in x.values())
    if isinstance(x, list):
        return all(_finite(v) for v in x)
    return not isinstance(x, float) or math.isfinite(x)


def test_report_has_every_key_and_finite_numbers(report):
    _, r = report
    assert r['source'] == 'ros_graph' and r['sample_rate_hz'] == 20000.0
    for top, sub in KEYS.items():
        if isinstance(sub, dict):
            for k, fields in sub.items():
                assert all(f in r[top][k] for f in fields), (top, k)
        else:
            assert all(f in r[top] for f in sub), top
    learned = {'learned_erms_pct', 'learned_periods', 'best_first_sight_erms_pct',
               'best_first_sight_mode'}
    for row in [r['sine'][f] for f in ('1', '10', '50', '100')] + [r['triangle_50hz']]:
        assert {f'{t}_erms_pct' for t in TRACKING} | learned == set(row)
        assert row['learned_periods'] == QUICK_LEARNED_PERIODS
        # the best of the modes that do not learn, and which one it was
        first_sight = {m: row[f'{m}_erms_pct'] for m in FIRST_SIGHT}
        assert row['best_first_sight_erms_pct'] == min(first_sight.values())
        assert first_sight[row['best_first_sight_mode']] == row['best_first_sight_erms_pct']
    assert set(r['learning']) == {'sine_1hz_learned', 'sine_10hz_learned', 'sine_50hz_learned',
                                  'sine_100hz_learned', 'fig15_triangle_learned'}
    for name, x in r['learning'].items():
        assert len(x['erms_pct_per_period']) == QUICK_LEARNED_PERIODS, name
        # beside the trajectory's best first sight (the row the run belongs to)
        row = r['triangle_50hz'] if name.startswith('fig15') else \
            r['sine'][name.split('_')[1].removesuffix('hz')]
        assert x['first_sight_erms_pct'] == row['best_first_sight_erms_pct'], name
        assert x['worst_period_erms_pct'] == max(x['erms_pct_per_period']), name
        assert x['worst_period_over_first_sight'] == pytest.approx(
            x['worst_period_erms_pct'] / x['first_sight_erms_pct']), name
    assert {'preview_samples', 'max_gain', 'cutoff_hz'} <= set(r['design']['two_dof'])
    # scans anywhere (quick: 10 um low / mid / high and 60 um mid, at 100 Hz), both models
    sa = r['scans_anywhere']
    assert len(sa['rows']) == 8
    assert {x['model'] for x in sa['rows']} == {'modified_pi', 'generalised'}
    for row in sa['rows']:
        assert {'pp_um', 'centre_um', 'frequency_hz', 'model', 'mode',
                'first_sight_erms_pct'} <= set(row), row
        assert 0 < row['first_sight_erms_pct'] < 5, row
    assert sa['worst_pct']['lockstep']['100'] == max(
        x['first_sight_erms_pct'] for x in sa['rows'] if x['model'] == 'generalised')
    assert set(sa['minor_loop_validation_pct']) == {'modified_pi', 'generalised'}
    assert _finite({k: v for k, v in r.items() if k != 'experiments'})


def test_numbers_are_plausible(report):
    _, r = report
    h = r['hysteresis']
    assert 5 < h['open_loop_emhe_pct'] < 30            # the stage has real hysteresis
    assert h['feedforward_emhe_pct'] < h['open_loop_emhe_pct']
    assert r['identification']['hysteresis']['sigma_h_pct'] < 5
    assert any(abs(x['f_hz'] - 1878) < 50 for x in r['identification']['vibration']
               ['resonances'])
    assert r['loop']['missed_steps'] == 0 and r['loop']['steps'] > 10000
    for f in ('50', '100'):                             # 2-DOF beats feedback alone
        assert r['sine'][f]['two_dof_erms_pct'] < r['sine'][f]['with_vc_erms_pct']
    # the best feedback is the widest of the candidates, at the paper configuration's margins,
    # then a lag a decade below its crossover, the PI tuned again with it
    b = r['design']['best']
    widest = {k: v for k, v in b['candidates'].items() if not k.endswith('+ lag')}
    assert b['lag_enabled'] and b['structure'].endswith(' + lag')
    assert b['without_lag']['tracking_bandwidth_hz'] == max(widest.values()) >= \
        r['design']['with_notch']['tracking_bandwidth_hz']
    assert b['lag']['zero_hz'] == pytest.approx(0.1 * b['lag_crossover_hz'])
    assert b['s_at_hz']['1'] < b['without_lag']['s_at_hz']['1'] / 5
    assert b['s_at_hz']['10'] < b['without_lag']['s_at_hz']['10']
    # with the lag the loop is tuned to the targets' 6 dB; without it (learning runs) 7 dB
    assert b['gain_margin_db'] >= 6.0 and b['phase_margin_deg'] >= 45.0
    assert b['without_lag']['gain_margin_db'] >= 7.0
    assert b['kp'] == b['without_lag']['kp'] and b['lag']['kp'] >= b['kp']
    # the operator count tracked with is the one of lowest error on the validation record
    rows = r['identification']['hysteresis']['by_operators']
    ok = {n: x['validation_erms_pct'] for n, x in rows.items()
          if x['monotonic_limit_um'] is None or 0.95 * x['monotonic_limit_um'] >= 75.0}
    assert all(0 < x['validation_erms_pct'] < 20 for x in rows.values())
    assert str(r['identification']['hysteresis']['tracking_operators']) == min(ok, key=ok.get)


def test_bags_read_back_with_the_reported_counts(report):
    out, r = report
    # 2 identification runs, 4 validation runs (one per operator count), the table:
    # 3 multi-amplitude, step, 4 x 7 sines, 7 triangles
    assert len(r['experiments']) == 2 + 4 + len(paper_experiments(quick=True)) == 45
    for name, x in r['experiments'].items():
        bag = os.path.join(out, x['bag'])
        counts = topic_counts(bag)
        assert {t: n for t, n in counts.items() if n} == \
            {f'/{t}': n for t, n in x['messages'].items()} == \
            {'/controller_state_batch': x['messages']['controller_state_batch']}, name
        s = read_controller_state(bag)
        assert (s['run_id'] == x['run_id']).sum() == x['samples_in_run'] > 0
    # a learned run's figure is its last period, recomputed here from its bag
    x = r['experiments']['sine_50hz_learned']
    s = read_controller_state(os.path.join(out, x['bag']))
    sel = s['run_id'] == x['run_id']
    t0, t1 = x['window_s']
    n_last = int(round((t1 - t0) * r['sample_rate_hz']))
    assert n_last == 400
    last = {k: v[sel][-n_last:] for k, v in s.items()}
    assert e_rms_pct(last['measured_m'], last['reference_m']) == pytest.approx(
        r['sine']['50']['learned_erms_pct'], rel=1e-9)
    assert r['learning']['sine_50hz_learned']['erms_pct_per_period'][-1] == pytest.approx(
        r['sine']['50']['learned_erms_pct'], rel=1e-9)
    assert os.path.getsize(out / 'report.md') > 1000
    assert len(os.listdir(out / 'figures')) >= 10


def test_the_two_axis_stage_is_in_the_report_with_its_figures(report):
    out, r = report
    c = r['coupling']
    assert c['axes'] == ['x', 'y']
    for i in range(2):
        for j in range(2):
            want = c['simulated'][i][j]
            assert abs(c['identified'][i][j] - want) <= 0.05 * abs(want) + 1e-12, (i, j)
    s = r['raster']['100']['lockstep']
    for role in ('fast', 'slow'):
        assert {'first_sight_erms_pct', 'learned_erms_pct'} <= set(s[role])
        assert _finite(s[role])
    cpl = s['slow']['coupling_erms_pct']
    assert cpl['with_decoupling'] * 5 < cpl['without_decoupling']
    assert s['fast']['learned_erms_pct'] < s['fast']['first_sight_erms_pct']
    assert not any(row['fault'] for row in s['configs'].values())
    wrong = s['images']['wrong_pixels_pct']
    # the best first-sight loop's image beats both; the paper's chain and the open loop
    # are both near a random image at 100 Hz (35-40 % of the pixels wrong, 50 % random),
    # so their order is not a property (the quick run: eq. 2 34.8 / 35.3 %, the generalised
    # model 39.3 / 35.3 %)
    assert wrong['best'] < 0.5 * min(wrong['paper'], wrong['open_loop']), wrong
    for a in ('x', 'y'):
        lis = r['lissajous']['lockstep'][a]
        assert 0 < lis['first_sight_erms_pct'] < 1.0
        # learning starts as the decoupled first-sight loop (without the decoupling its
        # period 1 read 1.3 / 1.8x first sight on x / y)
        assert lis['learned_erms_pct_per_period'][1] < 1.05 * lis['first_sight_erms_pct'], a
    # the same raster on the wall-clock fast loop of both axes (10 kHz): complete, no
    # fault, the decoupling working (its samples equal lockstep's: test_stage_fast_loop)
    w = r['raster']['100']['wall_clock']
    assert _finite(w['fast']) and _finite(w['slow'])
    assert not any(row['fault'] for row in w['configs'].values())
    assert w['slow']['coupling_erms_pct']['with_decoupling'] * 5 < \
        w['slow']['coupling_erms_pct']['without_decoupling']
    assert 0 < w['fast']['first_sight_erms_pct'] < 2.0
    timing = r['stage']['wall_clock']['timing']
    assert timing['exceptions'] == 0 and timing['run_ticks'] > 10_000
    for a in ('x', 'y'):
        assert 0 < r['lissajous']['wall_clock'][a]['first_sight_erms_pct'] < 1.0
    figures = set(os.listdir(out / 'figures'))
    assert {'raster_image_100hz.png', 'raster_path_100hz.png', 'raster_lissajous.png'} <= \
        figures
    assert 'A two-axis stage' in (out / 'report.md').read_text()
