"""Vibration identification recovers eq. 8's resonances from white-noise data."""

import control
import numpy as np
from scipy import signal

from piezo_compensation.core.models import paper_model
from piezo_compensation.core.trajectories import generate
from piezo_compensation.core.vibration_id import identify_vibration


def test_recovers_eq8_resonances_through_zoh_and_one_sample_delay():
    rate = 20000.0
    g = control.sample_system(paper_model().tf(), 1 / rate, 'zoh') * \
        control.tf([1], [1, 0], 1 / rate)
    num, den = np.asarray(g.num[0][0]), np.asarray(g.den[0][0])
    num = np.concatenate([np.zeros(len(den) - len(num)), num])
    u = generate('noise', rate, 4.0, 1e-6, 30e-6, 5000.0, seed=1)
    y = signal.lfilter(num, den, u - 30e-6) + 30e-6
    y += np.random.default_rng(2).normal(0, 3e-9, len(y))
    fit = identify_vibration(u, y, rate)
    (f1, z1), (f2, z2) = fit.model.resonances()
    assert fit.fit_error_pct < 2.0
    assert abs(f2 - 1878.5) < 5 and abs(z2 - 0.0426) < 0.003
    assert abs(fit.model.dc_gain_raw() - 1.0) < 0.02
