"""2-DOF feedforward: the stable inverse FIR, streaming = batch, bounded gain
above the notch, and robustness to a wrong model on the offline plant."""

import dataclasses

import numpy as np
import pytest

from piezo_compensation.core import feedforward as ffm
from piezo_compensation.core.control_loop import ControlLoop
from piezo_compensation.core.models import paper_model
from piezo_compensation.core.parameters import (
    config_from_values,
    default_values,
    settings_from_values,
)
from piezo_sim.offline import run_closed_loop
from piezo_sim.plant import PiezoStagePlant, PlantParams

RATE = 20000.0


@pytest.fixture(scope='module')
def fir():
    return ffm.design_inverse_fir(paper_model(), RATE, preview_samples=80, cutoff_hz=1000.0,
                                  stop_hz=1500.0)


def test_inverse_has_unity_dc_bounded_gain_and_nothing_at_the_resonance(fir):
    f = np.array([0.0, 100.0, 1000.0, 1500.0, 1878.0, 3000.0, 9000.0])
    mag = np.abs(ffm.frequency_response(fir.taps, f, RATE))
    assert mag[0] == pytest.approx(1.0, abs=1e-12)
    assert fir.max_gain < 1.2
    assert fir.model_fit_error < 0.02
    assert np.all(mag[4:] < 0.02)          # at and above the resonance: (almost) nothing


def test_streaming_preview_equals_batch_delayed_by_p(fir):
    rng = np.random.default_rng(3)
    r = 30e-6 + 1e-6 * np.cumsum(rng.normal(size=3000))
    batch = ffm.apply(fir.taps, r)
    s = ffm.PreviewFir(fir.taps, initial_m=r[0])
    out = np.array([s.step(x) for x in np.concatenate([r, np.full(fir.preview_samples, r[-1])])])
    p = fir.preview_samples
    np.testing.assert_allclose(out[p:, 0], r, rtol=0, atol=0)
    np.testing.assert_allclose(out[p:, 1], batch, rtol=0, atol=1e-18)


def test_bad_taps_are_refused():
    for bad, why in (([1.0, 0.0], 'odd'), ([float('nan')], 'finite'), ([0.5], 'sum'),
                     ([100.0, -99.0, 0.0], 'exceeds')):
        with pytest.raises(ValueError, match=why):
            ffm.validate_taps(bad)
    v = default_values()
    v['two_dof.fir_taps'] = [0.5, 0.5]
    with pytest.raises(ValueError, match='odd number of taps'):
        config_from_values(v)


def _erms_pct(fir, f_hz, two_dof, plant_params):
    values = default_values()
    values.update({'pi.kp': 0.175, 'pi.ki': 1000.0, 'notch.enabled': True,
                   'notch.zeta1': 0.0426})
    n = int(RATE * max(2.0 / f_hz, 0.06))
    ref = 37.5e-6 + 30e-6 * np.sin(2 * np.pi * f_hz * np.arange(n) / RATE)
    values.update({'two_dof.enabled': two_dof, 'two_dof.fir_taps': list(fir.taps)})
    rec = run_closed_loop(PiezoStagePlant(plant_params), ControlLoop(
        settings_from_values(values)), references_m=ref)
    e = (rec.reference_m - rec.measured_m)[n // 2:]
    return 100 * np.sqrt(np.mean(e ** 2)) / 60e-6, rec.voltage_v


@pytest.mark.parametrize('gain, freq', [(1.0, 1.0), (0.9, 1.0), (1.1, 1.0), (1.0, 0.97),
                                        (1.0, 1.03), (0.9, 0.97), (1.1, 1.03)])
def test_two_dof_is_stable_and_beats_feedback_with_a_wrong_model(fir, gain, freq):
    plant = dataclasses.replace(PlantParams(), vibration_gain_scale=gain,
                                vibration_frequency_scale=freq)
    for f_hz in (50.0, 100.0):
        fb, _ = _erms_pct(fir, f_hz, False, plant)
        two, volts = _erms_pct(fir, f_hz, True, plant)
        assert np.all(np.isfinite(volts)) and volts.max() <= 150.0
        assert two < 0.5 * fb
