"""Vibration identification recovers eq. 8's resonances from white-noise data."""

import control
import numpy as np
from scipy import signal

from piezo_compensation.core.models import paper_model
from piezo_compensation.core.trajectories import generate
from piezo_compensation.core.vibration_id import identify_vibration

RATE = 20000.0


def _eq8_through_the_loop(noise_m=0.0):
    """White noise through eq. 8 as the loop sees it (ZOH + one sample), measured with
    ``noise_m`` of sensor noise: (discrete plant, u, y)."""
    g = control.sample_system(paper_model().tf(), 1 / RATE, 'zoh') * \
        control.tf([1], [1, 0], 1 / RATE)
    num, den = np.asarray(g.num[0][0]), np.asarray(g.den[0][0])
    num = np.concatenate([np.zeros(len(den) - len(num)), num])
    u = generate('noise', RATE, 4.0, 1e-6, 30e-6, 5000.0, seed=1)
    y = signal.lfilter(num, den, u - 30e-6) + 30e-6
    if noise_m:
        y = y + np.random.default_rng(2).normal(0, noise_m, len(y))
    return g, u, y


def test_recovers_eq8_resonances_through_zoh_and_one_sample_delay():
    rate = RATE
    _, u, y = _eq8_through_the_loop(3e-9)
    fit = identify_vibration(u, y, rate)
    (f1, z1), (f2, z2) = fit.model.resonances()
    assert fit.fit_error_pct < 2.0
    assert abs(f2 - 1878.5) < 5 and abs(z2 - 0.0426) < 0.003
    assert abs(fit.model.dc_gain_raw() - 1.0) < 0.02


def test_the_design_sees_the_identified_model_with_the_delay_it_was_identified_with():
    """design.plant_response of an identified model is the measured loop response (delay
    included) over the fit band; a stage model alone goes through ZOH + one sample."""
    from piezo_compensation.core import design
    from piezo_compensation.core.vibration_id import frequency_response
    rate = RATE
    g, u, y = _eq8_through_the_loop()
    fit = identify_vibration(u, y, rate)
    assert fit.model.delay_s == 1.5 / rate
    f, h, _ = frequency_response(u, y, rate)
    band = (f >= 20.0) & (f <= 1000.0)
    mine = design.plant_response(fit.model, f[band], rate)
    err = np.abs(mine - h[band]) / np.abs(h[band])
    assert err.max() < 0.02, err.max()             # as identified, delay included
    # the same model taken as a stage alone (re-sampled with a hold, one sample added)
    alone = dict(fit.model.to_dict()['vibration_model'], delay_s=0.0)
    from piezo_compensation.core.models import VibrationModel
    resampled = design.plant_response(VibrationModel.from_dict(alone), f[band], rate)
    assert (np.abs(resampled - h[band]) / np.abs(h[band])).max() > 5 * err.max()
    # the paper's stage model alone is exactly ZOH + one sample
    fp = np.array([10.0, 100.0, 1000.0])
    assert np.allclose(design.plant_response(paper_model(), fp, rate),
                       design.response(g, fp), rtol=1e-9)
