"""Design figures: our margins agree with python-control; the paper's Table 1 numbers."""

import control
import numpy as np
import pytest

from piezo_compensation.core import design
from piezo_compensation.core.models import paper_model
from piezo_compensation.core.notch import notch_from_model


@pytest.mark.parametrize('rate_hz', [None, 20000.0])
@pytest.mark.parametrize('kp, ki', [(0.1, 100.0), (0.3, 1000.0)])
def test_margins_agree_with_python_control(rate_hz, kp, ki):
    m = paper_model()
    fig = design.loop_figures(m, kp, ki, None, rate_hz)
    gm, pm, _, _ = control.stability_margins(design.pi_tf(kp, ki, rate_hz) *
                                             design.plant(m, rate_hz))[:4]
    assert fig.gain_margin_db == pytest.approx(20 * np.log10(gm), abs=0.05)
    assert fig.phase_margin_deg == pytest.approx(pm, abs=0.2)


def test_notch_raises_the_plant_gain_margin_and_autotune_meets_its_constraints():
    m = paper_model()
    n = notch_from_model(m.tf())
    gm0 = design.plant_gain_margin_db(m)
    gm1 = design.plant_gain_margin_db(m, n)
    assert gm1 > gm0 + 5
    t = design.autotune_pi(m, n, 20000.0, kp_grid=np.linspace(0, 1, 21),
                           ki_grid=np.logspace(2, 4, 21))
    assert t.figures.gain_margin_db >= 7.0 and t.figures.phase_margin_deg >= 45.0
    assert t.figures.bandwidth_hz > design.loop_figures(m, 0.1, 400, n, 20000.0).bandwidth_hz


def test_a_slow_loop_relaxes_the_1hz_bound_instead_of_giving_up():
    """1 kHz (the hardware default): no PI reaches |S(1 Hz)| <= 1 % with GM >= 7 dB; the
    next bound (3 %) is used and reported, and the margins still hold."""
    t = design.autotune_pi(paper_model(), None, 1000.0)
    assert t.s_at_1hz_max == 0.03
    assert t.figures.gain_margin_db >= 7.0 and t.figures.phase_margin_deg >= 45.0
    assert design.autotune_pi(paper_model(), None, 20000.0).s_at_1hz_max == 0.01


def test_no_design_trusts_a_band_that_ends_before_the_phase_crossover():
    """A model fitted only to 300 Hz shows no phase crossover: GM reads 'inf'. The loop gain
    at the band edge must still be GM below 0 dB, which rules the kp 1.375 design out."""
    import dataclasses

    from piezo_compensation.core.models import VibrationModel
    z, p, k = [-547.5 + 12510j, -547.5 - 12510j], [-502.5 + 11792j, -502.5 - 11792j], 1.0
    m = dataclasses.replace(VibrationModel(tuple(z), tuple(p), k), valid_max_hz=300.0)
    risky = design.loop_figures(m, 1.375, 562.0, None, 20000.0)
    assert risky.gain_margin_db == float('inf') and risky.edge_margin_db < 7.0
    t = design.autotune_pi(m, None, 20000.0)
    assert t.figures.edge_margin_db >= 7.0


def test_stage_yaml_keeps_the_notch_off_where_the_loop_cannot_use_it(tmp_path):
    from piezo_bringup.stage_identification import (
        controller_values,
        default_order,
        fit_band_hz,
        noise_band_hz,
    )
    from piezo_compensation.tools.param_files import write_parameter_file
    path = tmp_path / 'design.yaml'
    write_parameter_file(path, {'two_dof.fir_taps': [0.25, 0.5, 0.25]}, 'test')
    rep = {'notch': {'f0_hz': 1878.0, 'zeta1': 0.04, 'zeta2': 1.0}, 'notch_unusable': None,
           'discrete': {'with_notch': {'kp': 0.2, 'ki': 1000.0},
                        'without_notch': {'kp': 0.1, 'ki': 300.0}}}
    v, d, why = controller_values(rep, path, 20000.0, fit_band_hz(20000.0))
    assert v['notch.enabled'] and v['notch.f0_hz'] == 1878.0 and v['pi.ki'] == 1000.0
    assert v['two_dof.fir_taps'] == [0.25, 0.5, 0.25]
    v, d, why = controller_values(rep, path, 4000.0, fit_band_hz(4000.0))      # 0.45 fs
    assert not v['notch.enabled'] and 'notch.f0_hz' not in v and v['pi.ki'] == 300.0
    assert '1878.0 Hz is beyond' in why
    rep = dict(rep, notch=None, notch_unusable='the model has no resonance')
    v, d, why = controller_values(rep, path, 20000.0, 3500.0)
    assert not v['notch.enabled'] and 'no resonance' in why
    # the main job's bands at 20 kHz, scaled down for slow loops
    assert (noise_band_hz(20000.0), fit_band_hz(20000.0), default_order(20000.0)) == \
        (5000.0, 3500.0, 5)
    assert (noise_band_hz(2000.0), fit_band_hz(2000.0), default_order(2000.0)) == \
        (900.0, 800.0, 3)


def test_the_vc_sweeps_retune_the_pi_for_each_width_and_delay():
    """Notch width sweep: every row meets the margins with its own PI and is >= 6 dB deep;
    the joint design picks the widest bandwidth. Delay sweep: one sample is today's loop,
    and less delay never gives less bandwidth."""
    from piezo_compensation.tools.design_controller import joint_notch
    model = paper_model()
    rate = 20000.0
    notch = notch_from_model(model.tf())
    rows = design.notch_width_sweep(model, notch, rate)
    ok = [r for r in rows if r['feasible']]
    assert len(ok) >= 3
    for r in ok:
        assert r['depth_db'] >= 6.0 and r['gain_margin_db'] >= 7.0 - 1e-6
        assert r['phase_margin_deg'] >= 45.0 - 1e-6
    chosen, _ = joint_notch(model, notch, rate, 7.0, 45.0)
    best = max(ok, key=lambda r: r['tracking_bandwidth_hz'])
    assert chosen.zeta2 == best['zeta2'] and chosen.f0_hz == notch.f0_hz
    d = design.delay_sweep(model, chosen, rate, delays=(0, 1, 2))
    one = design.autotune_pi(model, None, rate)
    assert d[1]['without_notch_tracking_bandwidth_hz'] == pytest.approx(
        one.figures.tracking_bandwidth_hz)
    for tag in ('without_notch', 'with_notch'):
        bw = [r[f'{tag}_tracking_bandwidth_hz'] for r in d]
        assert bw[0] >= bw[1] >= bw[2]
    assert design.rhp_zeros_hz(model) == pytest.approx(
        sorted(abs(z) / (2 * np.pi) for z in model.tf().zeros() if z.real > 0))


def test_learning_goes_into_the_inverse_taper_only_beyond_the_feedback_bandwidth():
    """The measured rule (design_controller.learning_cutoff_hz's docstring): 20 kHz-like
    (feedback 611 Hz below the inverse's 1000 Hz edge) 80 % into the taper; 10 kHz-like
    (565 Hz above the 500 Hz edge, where 700 Hz froze) the edge. Through the tool: the
    paper model at 10 kHz writes the edge."""
    from types import SimpleNamespace

    from piezo_compensation.tools.design_controller import (
        learning_cutoff_hz,
        run_design,
        run_two_dof,
    )
    assert learning_cutoff_hz(SimpleNamespace(cutoff_hz=1000.0, stop_hz=1500.0), 611.0) \
        == pytest.approx(1400.0)
    assert learning_cutoff_hz(SimpleNamespace(cutoff_hz=500.0, stop_hz=750.0), 565.0) == 500.0
    model = paper_model()
    notch, out = run_design(model, 10000.0, 7.0, 45.0, None)
    d = out['discrete']['with_notch' if notch is not None else 'without_notch']
    fir, two_dof = run_two_dof(model, 10000.0, 40, 500.0, 750.0, d['bandwidth_hz'])
    assert d['bandwidth_hz'] > 500.0           # 628 Hz: the taper lies inside it
    assert two_dof['learning_cutoff_hz'] == 500.0
