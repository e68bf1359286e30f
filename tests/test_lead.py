"""The phase-lead section after the PI: its discretisation, the chain running it, the
learning's loop model with it, and the designer that tunes it with the PI."""

import dataclasses
import math

import numpy as np
import pytest
from scipy import signal

from piezo_compensation.core import design
from piezo_compensation.core import learning_design as lrd
from piezo_compensation.core.chain import ChainConfig, CompensationChain
from piezo_compensation.core.design import lead_discrete
from piezo_compensation.core.lead import LeadParams, lead_biquad_coefficients
from piezo_compensation.core.models import paper_model
from piezo_compensation.core.parameters import default_values, settings_from_values
from piezo_compensation.core.sections import Biquad

RATE = 20000.0
LEAD = LeadParams(1600.0, 4800.0, 5000.0)


@pytest.mark.parametrize('params', [LEAD, LeadParams(1000.0, 3000.0, 0.0)])
def test_the_section_streams_as_its_discrete_transfer_function(params):
    sysd = lead_discrete(params, RATE)
    assert sysd.dt == 1.0 / RATE
    c = lead_biquad_coefficients(params, RATE)
    x = np.random.default_rng(2).standard_normal(4000)
    ref = signal.lfilter(np.asarray(sysd.num[0][0], float), np.asarray(sysd.den[0][0], float), x)
    bq = Biquad(c)
    np.testing.assert_allclose([bq.step(float(v)) for v in x], ref, atol=1e-12)
    # DC gain 1; between the zero and the pole, phase above what the low-pass alone gives
    assert abs(sysd(1.0)) == pytest.approx(1.0, rel=1e-12)
    mid = math.sqrt(params.zero_hz * params.pole_hz)
    lowpass_only = -math.atan(mid / params.lowpass_hz) if params.lowpass_hz else 0.0
    lead = np.angle(sysd(np.exp(2j * math.pi * mid / RATE))) - lowpass_only
    assert lead > math.radians(20)


@pytest.mark.parametrize('bad, match', [
    (LeadParams(2000.0, 1000.0), 'zero_hz'), (LeadParams(1000.0, 9500.0), '0.45'),
    (LeadParams(1000.0, 3000.0, -5.0), 'lowpass'), (LeadParams(math.nan, 3000.0), 'finite')])
def test_bad_sections_are_refused_with_the_reason(bad, match):
    with pytest.raises(ValueError, match=match):
        bad.validated(RATE)


def test_an_invalid_section_is_refused_only_once_it_is_switched_on():
    v = default_values()
    v.update({'rate_hz': 5000.0, 'notch.f0_hz': 1878.0, 'lead.zero_hz': 1500.0,
              'lead.pole_hz': 6000.0})
    settings_from_values(v)                        # off: a placeholder at this rate is fine
    v['lead.enabled'] = True
    with pytest.raises(ValueError, match='pole_hz'):
        settings_from_values(v)


def test_the_chain_runs_the_section_after_the_pi_and_engages_without_a_step():
    base = ChainConfig(kp=0.3, ki=1500.0, feedforward_enabled=False)
    on = base.with_(lead_enabled=True, lead=LEAD)
    chain = CompensationChain(base)
    for _ in range(2000):                           # settle on a constant error
        chain.step(20e-6, 19.9e-6)
    before, pi0 = chain.notch_output_m, chain.pi_output_m
    chain.apply(on)
    ref = Biquad(lead_biquad_coefficients(LEAD, RATE))   # the section, on its own
    ref.reset_to(pi0)
    chain.step(20e-6, 19.9e-6)
    # engaged on the PI output: the next output moves by one PI step, not by a transient
    assert chain.notch_output_m == pytest.approx(before, abs=1e-8)
    assert chain.notch_output_m == pytest.approx(ref.step(chain.pi_output_m), abs=1e-15)
    for k in range(50):                             # and it filters the PI output after
        chain.step(20e-6 + 1e-7 * math.sin(k), 19.9e-6)
        assert chain.notch_output_m == pytest.approx(ref.step(chain.pi_output_m), abs=1e-15)


def test_the_learning_loop_model_includes_the_section():
    v = default_values()
    v.update({'pi.kp': 0.3, 'pi.ki': 1500.0, 'lead.enabled': True, 'lead.zero_hz': 1600.0,
              'lead.pole_hz': 4800.0, 'lead.lowpass_hz': 5000.0})
    cfg = settings_from_values(v).chain
    taps = (1.0,)                                   # G = 1/F = 1
    f = np.array([10.0, 200.0, 1000.0])
    c = design.response(design.pi_tf(0.3, 1500.0, RATE), f) * \
        design.response(design.lead_sys(LEAD, RATE), f)
    np.testing.assert_allclose(lrd.loop_response(cfg, taps, False, f), c / (1 + c),
                               rtol=1e-9)


def test_the_designer_buys_bandwidth_within_the_same_margins():
    """Eq. 8 as identified (1.5 samples of delay), 20 kHz, GM >= 7 dB, PM >= 45 deg."""
    model = dataclasses.replace(paper_model(), delay_s=1.5 / RATE)
    pi = design.autotune_pi(model, None, RATE, 7.0, 45.0)
    lt = design.autotune_lead(model, None, RATE, 7.0, 45.0)
    fig = lt.pi.figures
    assert fig.gain_margin_db >= 7.0 and fig.phase_margin_deg >= 45.0 and fig.stable
    # the figures of the loop as designed, recomputed on their own
    again = design.loop_figures(model, lt.pi.kp, lt.pi.ki, None, RATE, lead_params=lt.lead)
    assert again.tracking_bandwidth_hz == fig.tracking_bandwidth_hz
    # measured: 213.6 vs 204.5 Hz; the delay, which no lead takes out, limits the rest
    assert fig.tracking_bandwidth_hz > 1.03 * pi.figures.tracking_bandwidth_hz
    assert lt.lead in design.lead_candidates(RATE)


def test_the_vectorised_search_picks_what_checking_every_pair_picks():
    model = dataclasses.replace(paper_model(), delay_s=1.5 / RATE)
    kp_grid, ki_grid = np.linspace(0.0, 1.5, 21), np.logspace(1, 5, 21)
    r = design.autotune_pi(model, None, RATE, 7.0, 45.0, kp_grid=kp_grid, ki_grid=ki_grid)
    f = design.model_grid_hz(model, RATE, n=1500)
    base = design.plant_response(model, f, RATE)
    best = None
    for kp in kp_grid:
        for ki in ki_grid:
            L = base * design.response(design.pi_tf(kp, ki, RATE), f)
            s1 = abs(1 / (1 + L[np.argmin(abs(f - 1.0))]))
            fig = design.figures_from_response(L, f)
            if s1 <= 0.01 and fig.stable and fig.gain_margin_db >= 7 and \
                    fig.edge_margin_db >= 7 and fig.phase_margin_deg >= 45 and \
                    fig.peak_db <= 3 and (best is None or fig.tracking_bandwidth_hz > best[2]):
                best = (kp, ki, fig.tracking_bandwidth_hz)
    assert (r.kp, r.ki) == pytest.approx(best[:2])
