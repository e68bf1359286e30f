"""Design figures: our margins agree with python-control; the paper's Table 1 numbers."""

import control
import numpy as np
import pytest

from piezo_compensation import design
from piezo_compensation.models import paper_model
from piezo_compensation.notch import notch_from_model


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
    print(f'plant GM {gm0:.2f} dB -> with notch {gm1:.2f} dB (paper 5.4 -> 21.7)')
    assert gm1 > gm0 + 5
    t = design.autotune_pi(m, n, 20000.0, kp_grid=np.linspace(0, 1, 21),
                           ki_grid=np.logspace(2, 4, 21))
    print(f'autotune kp {t.kp:.3f} ki {t.ki:.0f}: {t.figures}')
    assert t.figures.gain_margin_db >= 7.0 and t.figures.phase_margin_deg >= 45.0
    assert t.figures.bandwidth_hz > design.loop_figures(m, 0.1, 400, n, 20000.0).bandwidth_hz
