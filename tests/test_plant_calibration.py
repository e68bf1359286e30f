"""The simulated stage against docs/design.md §6: each test prints the figure it checks."""

import numpy as np

from piezo_compensation.core import metrics
from piezo_compensation.core.trajectories import generate
from piezo_compensation.core.vibration_id import identify_vibration
from piezo_sim.plant import PiezoStagePlant, PlantParams

RATE = 20000.0


def test_full_voltage_gives_about_75_um():
    p = PiezoStagePlant(PlantParams(sensor_noise_m=0.0))
    y = p.run(np.full(int(RATE * 2), 150.0))
    assert 72e-6 < y[-1] < 76e-6


def test_open_loop_multi_amplitude_emhe_is_about_13_pct():
    yd = generate('multi_amplitude', RATE, 1.4, 25e-6, 30e-6, 5.0)
    y = PiezoStagePlant().run(150.0 * yd / 75e-6)      # linear voltage map
    n0 = int(0.2 * RATE)
    e = metrics.e_mhe_pct(y[n0:], yd[n0:])
    assert 11.0 < e < 15.0


def test_creep_after_a_step_is_1_to_3_pct_over_10_s():
    p = PiezoStagePlant(PlantParams(sensor_noise_m=0.0, vibration_enabled=False))
    y = p.run(np.full(int(RATE * 10), 100.0))
    early = y[int(0.01 * RATE)]
    drift = (y[-1] - early) / y[-1] * 100
    assert 1.0 <= drift <= 3.0


def test_resonances_and_noise():
    p = PiezoStagePlant(PlantParams(sensor_noise_m=0.0, adc_bits=24))
    rng = np.random.default_rng(0)
    v = 75.0 + 2.0 * rng.standard_normal(int(RATE * 4))
    y = p.run(v)
    fit = identify_vibration(v, y, RATE, delay_samples=0.5)   # ZOH only: no controller
    (f1, z1), (f2, z2) = fit.model.resonances()
    assert abs(f2 - 1878) < 10 and abs(z2 - 0.043) < 0.005
    assert abs(f1 - 1633) < 100 and abs(z1 - 0.83) < 0.1
    quiet = PiezoStagePlant().run(np.full(int(RATE * 0.5), 75.0))
    sigma = np.std(np.diff(quiet[2000:])) / np.sqrt(2)
    assert 2.5e-9 < sigma < 3.6e-9


def test_plant_is_deterministic_for_a_seed_and_batch_equals_streaming():
    v = 60 + 40 * np.sin(np.linspace(0, 20, 5000))
    a = PiezoStagePlant(PlantParams(seed=7)).run(v)
    p = PiezoStagePlant(PlantParams(seed=7))
    b = np.array([p.step(float(x)).position_m for x in v])
    assert np.array_equal(a, b)
    assert not np.array_equal(a, PiezoStagePlant(PlantParams(seed=8)).run(v))
