"""Direct-inverse identification (LSQ and PSO) recovers a known model from noisy data."""

import numpy as np
import pytest

from piezo_compensation.core import metrics
from piezo_compensation.core.hysteresis import HysteresisParams, ModifiedPrandtlIshlinskii
from piezo_compensation.core.identification import fit_inverse
from piezo_compensation.core.trajectories import generate


def _data(noise_v=0.05):
    true = HysteresisParams(p1=0.35, p2=0.75, position_scale_m=60e-6, voltage_scale_v=150.0,
                            weights=(0.0, -0.06, -0.05, -0.04, -0.03, -0.02, -0.015, -0.01,
                                     -0.005, -0.002))
    y = generate('multi_amplitude', 2000.0, 3.5, 30e-6, 30e-6, 2.0)
    v, _ = ModifiedPrandtlIshlinskii(true).evaluate(y)
    v = v + np.random.default_rng(1).normal(0, noise_v, len(v))
    return true, y, v


def test_lsq_recovers_known_inverse_model():
    true, y, v = _data()
    fit = fit_inverse(y, v, 'lsq', position_scale_m=60e-6)
    v_true, _ = ModifiedPrandtlIshlinskii(true).evaluate(y)
    pred, _ = ModifiedPrandtlIshlinskii(fit.params).evaluate(y)
    assert metrics.e_maxh_pct(v_true, pred) < 0.2       # model error well below the noise
    assert fit.sigma_h_pct < 0.05
    assert np.allclose(fit.params.weights[1:], true.weights[1:], atol=0.01)


def test_pso_reaches_nearly_the_lsq_optimum_on_the_same_data():
    _, y, v = _data()
    lsq = fit_inverse(y, v, 'lsq', position_scale_m=60e-6)
    pso = fit_inverse(y, v, 'pso', position_scale_m=60e-6, seed=4)
    again = fit_inverse(y, v, 'pso', position_scale_m=60e-6, seed=4)
    assert pso.params == again.params                  # seeded: reproducible
    assert lsq.sigma_h_pct <= pso.sigma_h_pct + 1e-12  # LSQ is the exact optimum
    assert pso.sigma_h_pct < lsq.sigma_h_pct + 0.1        # within 0.1 % of range


def test_identified_weights_respect_the_clockwise_inverse_bounds():
    _, y, v = _data()
    fit = fit_inverse(y, v, 'lsq', position_scale_m=60e-6)
    assert fit.params.weights[0] == 0.0
    assert all(b <= 0.0 for b in fit.params.weights[1:])


def test_a_record_that_does_not_move_gets_a_clear_error():
    """A loop that faulted holds its safe voltage and reads one ADC code: the fit says so
    instead of failing inside lstsq on 0 / 0."""
    flat = np.zeros(500)
    with pytest.raises(ValueError, match='does not move'):
        fit_inverse(flat, flat, 'lsq', 10)
    with pytest.raises(ValueError, match='does not move'):
        fit_inverse(np.linspace(0.0, 50e-6, 500), np.full(500, 20.0), 'lsq', 10)
