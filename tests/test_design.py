"""Design figures: our margins agree with python-control; the paper's Table 1 numbers."""

import dataclasses

import control
import numpy as np
import pytest

from piezo_compensation.core import design
from piezo_compensation.core import feedforward as ffm
from piezo_compensation.core.design import notch_from_model
from piezo_compensation.core.models import paper_model


@pytest.mark.parametrize('rate_hz', [None, 20000.0])
@pytest.mark.parametrize('kp, ki', [(0.1, 100.0), (0.3, 1000.0)])
def test_margins_agree_with_python_control(rate_hz, kp, ki):
    m = paper_model()
    fig = design.loop_figures(m, kp, ki, None, rate_hz)
    gm, pm, _, _ = control.stability_margins(design.pi_tf(kp, ki, rate_hz) *
                                             design.plant(m, rate_hz))[:4]
    assert fig.gain_margin_db == pytest.approx(20 * np.log10(gm), abs=0.05)
    assert fig.phase_margin_deg == pytest.approx(pm, abs=0.2)


@pytest.mark.parametrize('rate_hz', [10000.0, 20000.0])
def test_tracking_bandwidths_in_squared_magnitudes_equal_the_complex_form(rate_hz):
    m = paper_model()
    f = design.model_grid_hz(m, rate_hz, n=1500)
    base = design.plant_response(m, f, rate_hz, 1)
    integral = design.response(design.pi_tf(0.0, 1.0, rate_hz), f)
    kp_grid, ki_grid = np.linspace(0.0, 1.5, 61), np.logspace(1, 5, 81)
    want = {}
    for kp in kp_grid:              # |S| and |T| of L = base (kp + ki I), as written
        for ki in ki_grid:
            L = base * (kp + ki * integral)
            s = np.abs(1.0 / (1.0 + L))
            above = np.flatnonzero(s > 10 ** (-3 / 20))
            if np.max(np.abs(L) * s) <= 10 ** (3 / 20) and abs(L[-1]) <= 10 ** (-7 / 20):
                want[(float(kp), float(ki))] = float(f[above[0]] if len(above) else f[-1])
    got = design._tracking_bandwidths(base, integral, f, kp_grid, ki_grid, 3.0, 7.0)
    assert len(want) > 100 and got == want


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


def _identified_like(rate_hz):
    """The paper's model as an identification at ``rate_hz`` returns it: with the loop's
    1.5 samples of delay (hold and computation) attached, fitted to 0.4 of the rate."""
    return dataclasses.replace(paper_model(), delay_s=1.5 / rate_hz,
                               valid_max_hz=min(3500.0, 0.4 * rate_hz))


@pytest.mark.parametrize('rate_hz', [5000.0, 20000.0])
def test_plant_taps_respond_as_the_model_with_its_delay(rate_hz):
    model = _identified_like(rate_hz)
    taps, err = design.plant_taps(model, rate_hz)
    assert len(taps) == 2 * round(design.PLANT_TAPS_S * rate_hz) + 1
    f = np.linspace(0.0, 0.45 * rate_hz, 300)
    want = design.plant_response(model, f, rate_hz)
    got = ffm.frequency_response(taps, f, rate_hz)
    assert np.max(np.abs(got - want)) / np.max(np.abs(want)) < 1e-3
    assert err < 1e-3


@pytest.mark.parametrize('rate_hz', [5000.0, 20000.0])
def test_the_learning_cut_stops_where_a_shifted_mode_would_stop_the_update(rate_hz):
    """The cut: where the update stops contracting (by 0.9 a period) for gain +-10 % / modes
    +-3 %, else the model's fitted band. The paper's mode (zeta 0.043) passes; the same
    mode 10 times less damped does not, and the cut stops under it moved up 3 %."""
    model = _identified_like(rate_hz)
    t = design.autotune_pi(model, None, rate_hz)
    cut = design.learning_cutoff(model, t.kp, t.ki, None, None, rate_hz)
    assert 1000.0 < cut.cutoff_hz <= model.valid_max_hz
    assert cut.worst_contraction <= design.LEARNING_CONTRACTION_MAX
    sharp = dataclasses.replace(model, poles=tuple(
        complex(0.1 * p.real, p.imag) if abs(p.imag) > 1e4 else p for p in model.poles))
    f_mode = max(f for f, _ in sharp.resonances())
    cut = design.learning_cutoff(sharp, t.kp, t.ki, None, None, rate_hz)
    assert 1000.0 < cut.cutoff_hz < 1.03 * f_mode
    assert 'would contract' in cut.limited_by
    with pytest.raises(ValueError, match='learning gain'):
        design.learning_cutoff(model, t.kp, t.ki, None, None, rate_hz, learning_gain=2.5)

