"""Notch (eq. 7, 9), biquad vs lfilter, PI anti-windup and bumpless gains, limiter."""

import math

import numpy as np
import pytest
from piezo_common.limits import OutputLimiter, VoltageLimits
from scipy import signal

from piezo_compensation.core.design import (
    lead_discrete,
    notch_discrete,
    notch_from_model,
    section_coefficients,
)
from piezo_compensation.core.lead import LeadParams, lead_biquad_coefficients
from piezo_compensation.core.models import paper_model
from piezo_compensation.core.notch import NotchParams, biquad_coefficients
from piezo_compensation.core.pi_controller import PIController
from piezo_compensation.core.sections import Biquad


def test_notch_from_eq8_gives_eq9():
    n = notch_from_model(paper_model().tf())
    w0 = 2 * math.pi * n.f0_hz
    assert n.f0_hz == pytest.approx(1878, abs=1)
    assert 2 * n.zeta1 * w0 == pytest.approx(1005, abs=1)
    assert 2 * n.zeta2 * w0 == pytest.approx(23600, abs=10)


def test_notch_refuses_f0_above_0_45_fs():
    with pytest.raises(ValueError, match='0.45'):
        notch_discrete(NotchParams(f0_hz=9001.0), 20000.0)


def test_prewarped_notch_has_its_minimum_at_f0():
    p = NotchParams(1878.0, 0.0426, 1.0)
    sysd = notch_discrete(p, 20000.0)
    mag = abs(sysd(np.exp(2j * np.pi * p.f0_hz / 20000.0)))
    assert mag == pytest.approx(p.zeta1 / p.zeta2, rel=1e-6)


@pytest.mark.parametrize('rate_hz', [5000.0, 10000.0, 20000.0])
def test_the_loops_tustin_equals_python_controls(rate_hz):
    """The loop process discretises by hand (no python-control there): the same sections
    as ``control.sample_system``, notch pre-warped, lead first and second order."""
    for notch in (NotchParams(1878.0, 0.0426, 1.0), NotchParams(900.0, 0.2, 0.7)):
        ours = biquad_coefficients(notch, rate_hz)
        theirs = section_coefficients(notch_discrete(notch, rate_hz))
        assert ours == pytest.approx(theirs, rel=1e-12, abs=1e-12)
    for lead in (LeadParams(1500.0, 2000.0, 0.0), LeadParams(1200.0, 2200.0, 1800.0)):
        ours = lead_biquad_coefficients(lead, rate_hz)
        theirs = section_coefficients(lead_discrete(lead, rate_hz))
        assert ours == pytest.approx(theirs, rel=1e-12, abs=1e-12)


def test_biquad_streaming_equals_lfilter_and_batch():
    c = biquad_coefficients(NotchParams(1878.0, 0.0426, 1.0), 20000.0)
    x = np.random.default_rng(0).standard_normal(5000)
    ref = signal.lfilter([c[0], c[1], c[2]], [1.0, c[3], c[4]], x)
    bq = Biquad(c)
    stream = np.array([bq.step(float(v)) for v in x])
    batch, zf = Biquad(c).filter(x)
    assert np.allclose(stream, ref, atol=1e-12)
    assert np.array_equal(stream, batch)
    assert zf == bq.state


def test_pi_anti_windup_bounds_the_integrator_for_10_s_at_the_clamp():
    ts = 1 / 20000
    pi = PIController(0.1, 400.0, ts, integral_min=-75e-6, integral_max=150e-6)
    for _ in range(int(10 / ts)):                     # 10 s against the upper clamp
        pi.step(50e-6, saturated_high=True)
    assert pi.integral == 0.0                          # conditional integration: frozen
    pi2 = PIController(0.1, 400.0, ts, integral_min=-75e-6, integral_max=150e-6)
    for _ in range(int(10 / ts)):                      # unflagged: the clamp still bounds it
        pi2.step(50e-6)
    assert pi2.integral == 150e-6


def test_pi_gain_change_is_bumpless():
    pi = PIController(0.1, 100.0, 1e-4)
    for _ in range(100):
        before = pi.step(1e-6)
    pi.set_gains(0.5, 400.0)
    # output for the same error right after the change equals the output before it,
    # apart from one sample of integration
    after = pi.kp * 1e-6 + pi.integral
    assert after == pytest.approx(before + 100.0 * 1e-4 * 1e-6, rel=1e-9)


@pytest.mark.parametrize('v', [float('nan'), float('inf'), -float('inf'), 1e308, -1e308, -1e-9])
def test_limiter_keeps_voltage_legal_whatever_arrives(v):
    ts = 1 / 20000
    lim = OutputLimiter(VoltageLimits(0.0, 150.0, 2e5), ts, initial_v=75.0)
    out = lim.step(v)
    assert 0.0 <= out <= 150.0 and abs(out - 75.0) <= 2e5 * ts + 1e-12


def test_full_range_step_follows_within_slew_and_never_past_the_clamp():
    ts = 1 / 20000
    lim = OutputLimiter(VoltageLimits(0.0, 150.0, 2e5), ts)
    out = [lim.step(400.0) for _ in range(100)]
    steps = np.diff([0.0] + out)
    assert np.all(steps <= 2e5 * ts + 1e-12) and max(out) == 150.0
