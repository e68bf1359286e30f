"""The simulated stage of several axes (``piezo_sim.stage_plant``): one axis is the bare
plant to the bit, the coupling is what its parameters say, bad parameters are refused."""

import math
import os

import numpy as np
import pytest

from piezo_compensation.tools.param_files import read_parameter_file
from piezo_sim.plant import PiezoStagePlant, PlantParams
from piezo_sim.stage_plant import StageParams, StagePlant, stage_params_from_values

CONFIG = os.path.join(os.path.dirname(__file__), '..', 'src', 'piezo_bringup', 'config',
                      'xy_stage_sim.yaml')


def _commands(n: int, rate_hz: float = 20000.0) -> np.ndarray:
    t = np.arange(n) / rate_hz
    return 75.0 + 60.0 * np.sin(2 * np.pi * 40.0 * t) + 5.0 * np.sin(2 * np.pi * 1700.0 * t)


def test_one_axis_equals_the_bare_plant_to_the_bit() -> None:
    bare, stage = PiezoStagePlant(PlantParams(seed=3)), StagePlant(
        StageParams(plants=(PlantParams(seed=3),)))
    for c in _commands(4000):
        a, (b,) = bare.step(float(c)), stage.step([float(c)])
        assert (a.position_m, a.sensor_voltage_v, a.adc_saturated, a.piezo_voltage_v) == \
            (b.position_m, b.sensor_voltage_v, b.adc_saturated, b.piezo_voltage_v)


def test_move_then_sense_equals_step() -> None:
    a, b = PiezoStagePlant(), PiezoStagePlant()
    for c in _commands(2000):
        y, v = b.move(float(c))
        assert a.step(float(c)) == b.sense(y, v)


def test_static_coupling_shows_the_given_share_of_the_other_axis() -> None:
    quiet = PlantParams(sensor_noise_m=0.0)
    stage = StagePlant(StageParams(('x', 'y'), (quiet, quiet), ((0.0, 0.0), (0.02, 0.0)),
                                   ((0.0, 0.0), (0.0, 0.0))))
    alone = PiezoStagePlant(quiet)
    for c in np.linspace(0.0, 120.0, 20000):
        stage.step([float(c), 0.0])
        alone.step(float(c))
    x_true, y_true = stage.true_positions_m
    assert x_true == alone.true_position_m
    assert y_true == pytest.approx(0.02 * x_true, rel=1e-9)


def test_dynamic_coupling_rises_near_the_resonance_and_vanishes_at_dc() -> None:
    def share(f_hz: float) -> float:
        quiet = PlantParams(sensor_noise_m=0.0)
        stage = StagePlant(StageParams(('x', 'y'), (quiet, quiet),
                                       ((0.0, 0.0), (0.01, 0.0)), ((0.0, 0.0), (0.04, 0.0))))
        n = 8000
        t = np.arange(n) / 20000.0
        ys, xs = [], []
        for c in 75.0 + 2.0 * np.sin(2 * np.pi * f_hz * t):
            stage.step([float(c), 0.0])
            x, y = stage.true_positions_m
            xs.append(x)
            ys.append(y)
        x_ac, y_ac = np.ptp(xs[n // 2:]), np.ptp(ys[n // 2:])
        return float(y_ac / x_ac)

    low, near = share(20.0), share(1878.0)
    assert low == pytest.approx(0.01, rel=0.05)       # the static share alone
    assert near > 2.0 * low                            # the dynamic part adds at resonance


def test_the_xy_config_reads_into_two_different_axes() -> None:
    p = stage_params_from_values(read_parameter_file(CONFIG))
    assert p.axes == ('x', 'y')
    x, y = p.plants
    assert y.vibration_frequency_scale == 0.8 and x.vibration_frequency_scale == 1.0
    assert (x.seed, y.seed) == (1, 2)
    assert p.static == ((0.0, 0.015), (0.022, 0.0))
    assert StagePlant(p).coupling_matrix() == [[1.0, 0.015], [0.022, 1.0]]


@pytest.mark.parametrize('values, words', [
    ({'axes': ['x', 'x']}, 'must differ'),
    ({'axes': ['x', 'y', 'z', 'w']}, '1 to 3 axes'),
    ({'axes': ['X']}, 'lower-case'),
    ({'axes': ['x', 'y'], 'coupling.static': [0.0, 0.01, 0.02]}, 'need 4'),
    ({'axes': ['x', 'y'], 'coupling.static': [0.0, math.nan, 0.0, 0.0]}, 'finite'),
    ({'axes': ['x', 'y'], 'coupling.static': [0.0, 0.5, 0.0, 0.0]}, 'within'),
    ({'axes': ['x', 'y'], 'z.seed': 3.0}, "unknown stage parameter 'z.seed'"),
    ({'axes': ['x'], 'vibration.frequency': 1.0}, 'unknown stage parameter'),
])
def test_bad_stage_parameters_are_refused_with_the_reason(values: dict, words: str) -> None:
    with pytest.raises(ValueError, match=words):
        stage_params_from_values(values)
