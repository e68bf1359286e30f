"""The phase-lag on the error (core/lag.py): the section as its transfer function, its place
in the chain (before the PI, from rest), the learning's and the design's loop models with it,
and the designer's rule (a decade below the crossover, the PI tuned again to the margins)."""

import dataclasses
import math

import numpy as np
import pytest
from scipy import signal

from piezo_compensation.core import design
from piezo_compensation.core import learning_design as lrd
from piezo_compensation.core.chain import ChainConfig, CompensationChain
from piezo_compensation.core.design import lag_discrete
from piezo_compensation.core.lag import LagParams, lag_biquad_coefficients
from piezo_compensation.core.models import paper_model
from piezo_compensation.core.parameters import default_values, settings_from_values
from piezo_compensation.core.sections import Biquad

RATE = 20000.0
LAG = LagParams(30.0, 1.0)


def test_the_section_streams_as_its_discrete_transfer_function():
    sysd = lag_discrete(LAG, RATE)
    assert sysd.dt == 1.0 / RATE
    x = np.random.default_rng(3).standard_normal(4000)
    ref = signal.lfilter(np.asarray(sysd.num[0][0], float), np.asarray(sysd.den[0][0], float), x)
    bq = Biquad(lag_biquad_coefficients(LAG, RATE))
    np.testing.assert_allclose([bq.step(float(v)) for v in x], ref, atol=1e-12)
    # 30x at DC, 1 far above the zero, phase lag between pole and zero
    assert abs(sysd(1.0)) == pytest.approx(LAG.dc_gain, rel=1e-12)
    assert abs(sysd(np.exp(2j * math.pi * 3000.0 / RATE))) == pytest.approx(1.0, abs=1e-3)
    assert np.angle(sysd(np.exp(2j * math.pi * 5.0 / RATE))) < -math.radians(45)


@pytest.mark.parametrize('bad, match', [
    (LagParams(1.0, 30.0), 'pole_hz'), (LagParams(30.0, 0.0), 'pole_hz'),
    (LagParams(9500.0, 1.0), '0.45'), (LagParams(math.inf, 1.0), 'finite')])
def test_bad_sections_are_refused_with_the_reason(bad, match):
    with pytest.raises(ValueError, match=match):
        bad.validated(RATE)


def test_an_invalid_lag_is_refused_only_once_it_is_switched_on():
    v = default_values()
    v.update({'lag.zero_hz': 1.0, 'lag.pole_hz': 5.0})
    settings_from_values(v)
    v['lag.enabled'] = True
    with pytest.raises(ValueError, match='pole_hz'):
        settings_from_values(v)


def test_the_chain_integrates_the_lagged_error_and_engages_from_rest():
    base = ChainConfig(kp=0.3, ki=1500.0, feedforward_enabled=False)
    chain = CompensationChain(base)
    for _ in range(500):
        chain.step(20e-6, 19.9e-6)
    chain.apply(base.with_(lag_enabled=True, lag=LAG))
    ref = Biquad(lag_biquad_coefficients(LAG, RATE))     # the section alone, from rest
    pi = chain.pi
    for k in range(200):
        e = 20e-6 + 1e-7 * math.sin(0.1 * k) - 19.9e-6
        integral, kp = pi.integral, pi.kp
        chain.step(20e-6 + 1e-7 * math.sin(0.1 * k), 19.9e-6)
        lagged = ref.step(e)
        assert chain.error_m == pytest.approx(e, abs=1e-18)     # the error as published
        assert chain.pi_output_m == pytest.approx(kp * lagged + integral, abs=1e-15)
    # a fault reset brings the section back to rest with the rest of the chain
    chain.latch_fault('test')
    chain.reset_fault()
    assert chain.lag.state == (0.0, 0.0)


def test_the_loop_models_include_the_section():
    v = default_values()
    v.update({'pi.kp': 0.3, 'pi.ki': 1500.0, 'lag.enabled': True, 'lag.zero_hz': 30.0,
              'lag.pole_hz': 1.0})
    cfg = settings_from_values(v).chain
    f = np.array([3.0, 30.0, 300.0])
    c = design.response(design.pi_tf(0.3, 1500.0, RATE), f) * \
        design.response(design.lag_sys(LAG, RATE), f)
    np.testing.assert_allclose(lrd.loop_response(cfg, (1.0,), False, f), c / (1 + c), rtol=1e-9)
    model = dataclasses.replace(paper_model(), delay_s=1.5 / RATE)
    g = design.plant_response(model, f, RATE)
    np.testing.assert_allclose(
        design.sensitivity_at(model, 0.3, 1500.0, None, None, LAG, RATE, f),
        np.abs(1 / (1 + g * c)), rtol=1e-9)


def test_the_designer_places_the_lag_a_decade_below_the_crossover_within_the_margins():
    """Eq. 8 as identified, 20 kHz, PI + lead tuned to GM >= 7 dB; then the lag."""
    model = dataclasses.replace(paper_model(), delay_s=1.5 / RATE)
    lt = design.autotune_lead(model, None, RATE, 7.0, 45.0)
    lg = design.autotune_lag(model, None, lt.lead, RATE, lt.pi.kp, lt.pi.ki, 7.0, 45.0)
    fc = design.gain_crossover_hz(model, lt.pi.kp, lt.pi.ki, None, lt.lead, RATE)
    assert lg.crossover_hz == fc
    assert lg.lag.zero_hz == pytest.approx(design.LAG_ZERO_PER_CROSSOVER * fc)
    assert lg.lag.dc_gain == pytest.approx(design.LAG_DC_GAIN)
    fig = lg.pi.figures
    assert fig.stable and fig.gain_margin_db >= 7.0 and fig.phase_margin_deg >= 45.0
    again = design.loop_figures(model, lg.pi.kp, lg.pi.ki, None, RATE, lead_params=lt.lead,
                                lag_params=lg.lag)
    assert again.tracking_bandwidth_hz == fig.tracking_bandwidth_hz
    # what it is for: far less of the feedforward's residual left at 1 and 10 Hz
    f = np.array([1.0, 10.0])
    s0 = design.sensitivity_at(model, lt.pi.kp, lt.pi.ki, None, lt.lead, None, RATE, f)
    s1 = design.sensitivity_at(model, lg.pi.kp, lg.pi.ki, None, lt.lead, lg.lag, RATE, f)
    assert s1[0] < s0[0] / 10 and s1[1] < s0[1] / 2


def test_a_learning_run_from_afar_plays_without_the_lag_and_the_lag_returns_after_it():
    """Started away from its trajectory, a learning run learns on the loop without the lag
    from its first period (the lag's tail of the start transient is no periodic error);
    its loop model is that loop. A plain run keeps the lag."""
    from piezo_compensation.core.control_loop import ControlLoop, TrajectorySpec, prepare_run
    from piezo_sim.offline import OfflineStage
    from piezo_sim.plant import PiezoStagePlant, PlantParams
    v = default_values()
    v.update({'pi.kp': 0.2, 'pi.ki': 1500.0, 'lag.enabled': True, 'lag.zero_hz': 30.0,
              'lag.pole_hz': 1.0})
    s = settings_from_values(v)
    spec = TrajectorySpec('sine', amplitude=5e-6, offset=30e-6, frequency_hz=100.0)
    without = settings_from_values({**v, 'lag.enabled': False})
    np.testing.assert_array_equal(prepare_run(s, spec, True, 3).design.filter,
                                  prepare_run(without, spec, True, 3).design.filter)
    loop = ControlLoop(s)
    st = OfflineStage(PiezoStagePlant(PlantParams()), loop)
    st.run(100)                               # at 0 m: outside the run's 25-35 um
    assert not loop.chain.lag_bypassed and loop.chain.lag.state != (0.0, 0.0)
    run = loop.start_trajectory(spec, learn=True, periods=3)
    st.run(run.n_samples // 2)
    assert not run.learner.observing
    assert loop.chain.lag_bypassed and loop.chain.lag.state == (0.0, 0.0)
    st.run(run.n_samples)                     # past its end: the lag is back, from rest
    assert not loop.chain.lag_bypassed and loop.chain.lag.state != (0.0, 0.0)
    # a plain run keeps it
    loop.start_trajectory(spec.__class__('sine', amplitude=5e-6, offset=30e-6,
                                         frequency_hz=100.0, duration_s=0.02))
    st.run(100)
    assert not loop.chain.lag_bypassed


def test_a_learning_run_observes_with_the_lag_then_learns_on_pi_gains_without_it():
    """lag.kp / lag.ki while the lag is in the loop (the design tunes that loop to 6 dB);
    pi.kp / pi.ki while it is bypassed or off; < 0 means pi.*. A learning run that starts
    on its trajectory plays the lag loop (a run seen once) until its first update, then
    bypasses it; the switch is bumpless: the PI's output for its last error does not
    jump."""
    from piezo_compensation.core.control_loop import ControlLoop, TrajectorySpec
    from piezo_sim.offline import OfflineStage
    from piezo_sim.plant import PiezoStagePlant, PlantParams
    v = default_values()
    v.update({'pi.kp': 0.2, 'pi.ki': 1500.0, 'lag.enabled': True, 'lag.zero_hz': 30.0,
              'lag.pole_hz': 1.0, 'lag.kp': 0.25, 'lag.ki': 1800.0})
    s = settings_from_values(v)
    assert s.chain.pi_gains(True) == (0.25, 1800.0) and s.chain.pi_gains(False) == (0.2, 1500.0)
    assert settings_from_values({**v, 'lag.kp': -1.0}).chain.pi_gains(True) == (0.2, 1800.0)
    assert settings_from_values({**v, 'lag.enabled': False}).chain.pi_gains(True) == \
        (0.2, 1500.0)
    loop = ControlLoop(s)
    st = OfflineStage(PiezoStagePlant(PlantParams()), loop)
    loop.set_setpoint(30e-6)
    st.run(300)
    pi = loop.chain.pi
    assert (pi.kp, pi.ki) == (0.25, 1800.0)
    spec = TrajectorySpec('sine', amplitude=5e-6, offset=30e-6, frequency_hz=100.0)
    run = loop.start_trajectory(spec, learn=True, periods=4)
    n = run.learner.n
    st.run(n + n // 2)                        # periods 0 and 1: observed with the lag
    assert run.learner.observing and loop.chain.trim.frozen
    assert not loop.chain.lag_bypassed and (pi.kp, pi.ki) == (0.25, 1800.0)
    st.run(n)                                 # period 1 gave the first update
    assert not run.learner.observing
    assert loop.chain.lag_bypassed and (pi.kp, pi.ki) == (0.2, 1500.0)
    st.run(2 * n)                             # past its end: the lag and its gains are back
    assert not loop.chain.lag_bypassed and (pi.kp, pi.ki) == (0.25, 1800.0)
    assert not loop.chain.trim.frozen
    # the loop's switch is in period 2: played, not learned from
    states = [r.state for r in st.learning_reports]
    assert states[1] == 'learning' and states[2].startswith('settling'), states
    # bumpless: at the switch the PI's output for the same error is the same
    chain = CompensationChain(s.chain)
    for _ in range(200):
        chain.step(20e-6, 19.5e-6)
    before = chain.pi.kp * chain.pi._last_error + chain.pi.integral
    chain.bypass_lag(True)
    assert chain.pi.kp * chain.pi._last_error + chain.pi.integral == pytest.approx(before)
    with pytest.raises(ValueError, match='lag.ki'):
        settings_from_values({**v, 'lag.ki': math.nan})
