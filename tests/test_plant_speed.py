"""The simulated plant's fast per-sample path equals the straightforward formulation.

``PiezoStagePlant.step`` stops the play-operator update at the first operator that does not
move and sums with ``map``; the reference below is the plain loop over all 48 operators and
every state, as the plant was first written. Both run on the same commands (slow and fast
sines of several amplitudes, steps, noise, values beyond the amplifier's range) and must give
the same samples to 1e-12 (relative to the stroke).
"""

import math

import numpy as np
import pytest

from piezo_sim.plant import PiezoStagePlant, PlantParams


class ReferencePlant(PiezoStagePlant):
    """Every operator and state updated on every sample, sums in plain loops."""

    def hysteresis(self, piezo_v):
        u = piezo_v / self.p.amplifier_max_v
        s = 0.0
        play = self._play
        for j, r in enumerate(self._r):
            z = play[j]
            if z < u - r:
                z = u - r
            elif z > u + r:
                z = u + r
            play[j] = z
            s += self._w[j] * z
        return self.p.stroke_m * self._shape(s) / self._hyst_norm

    def step(self, command_v):
        p = self.p
        v = self.piezo_voltage(command_v)
        h = self.hysteresis(v)
        acc = h
        for i, g in enumerate(self._creep_g):
            acc += g * self._creep[i]
        w = acc * self._creep_norm
        x = self._x
        y = self._D * w
        for i, ci in enumerate(self._C):
            y += ci * x[i]
        self._x = [sum(self._A[i][j] * x[j] for j in range(len(x))) + self._B[i] * w
                   for i in range(len(x))]
        for i, a in enumerate(self._creep_a):
            self._creep[i] = a * self._creep[i] + (1.0 - a) * h
        self.true_position_m = y
        if self._noise_i >= len(self._noise):
            self._noise = self._rng.standard_normal(self.NOISE_BLOCK).tolist()
            self._noise_i = 0
        n = self._noise[self._noise_i]
        self._noise_i += 1
        sensor_v = p.sensor_sign * (y + p.sensor_noise_m * n) / p.sensor_gain_m_per_v
        code = round(sensor_v / self._adc_lsb)
        saturated = code <= 0 or code >= self._adc_max_code
        code = min(max(code, 0), self._adc_max_code)
        meas_v = code * self._adc_lsb
        self.k += 1
        return meas_v * p.sensor_gain_m_per_v, meas_v, saturated, v


def _commands(rate_hz):
    rng = np.random.default_rng(3)
    t = np.arange(int(rate_hz)) / rate_hz                 # 1 s of each
    parts = [75 + 70 * np.sin(2 * np.pi * 100 * t),       # full stroke, fast
             40 + 30 * np.sin(2 * np.pi * 3 * t) + 5 * np.sin(2 * np.pi * 400 * t),  # minor loops
             np.repeat([0, 150, 20, 130, 60, 160, -10, 75], len(t) // 8),           # steps
             np.clip(75 + 30 * rng.standard_normal(len(t)), -20, 170)]               # noise
    return np.concatenate(parts).tolist() + [math.nan, 50.0]


@pytest.mark.parametrize('rate_hz', [10000.0, 20000.0])
def test_fast_step_equals_the_plain_formulation(rate_hz):
    params = PlantParams(rate_hz=rate_hz)
    fast, ref = PiezoStagePlant(params), ReferencePlant(params)
    tol = 1e-12 * params.stroke_m
    worst = 0.0
    codes_differ = 0
    for c in _commands(rate_hz):
        a, b = fast.step(c), ref.step(c)
        assert (a.adc_saturated, a.piezo_voltage_v) == (b[2], b[3]), (c, a, b)
        codes_differ += a.sensor_voltage_v != b[1]
        worst = max(worst, abs(fast.true_position_m - ref.true_position_m))
    assert worst <= tol, f'true position differs by {worst:.3g} m (tolerance {tol:.3g} m)'
    # the ADC reading is the true position quantised: equal unless it lies within 1e-12 of
    # a code boundary (never seen in these 4 s)
    assert codes_differ == 0, codes_differ
    assert fast._play == pytest.approx(ref._play, abs=1e-15)


def test_a_plant_rebuilt_from_its_state_goes_on_with_the_same_samples():
    """The driver hands the sim backend to its loop process as data (parameters and
    ``state()``): the stage goes on where it was, not from rest."""
    a = PiezoStagePlant(PlantParams(rate_hz=10000.0))
    for c in _commands(10000.0)[:5000]:
        a.step(c)
    b = PiezoStagePlant(PlantParams(rate_hz=10000.0))
    b.restore(a.state())
    for c in _commands(10000.0)[5000:8000]:
        assert a.step(c) == b.step(c)
    with pytest.raises(ValueError, match='other parameters'):
        PiezoStagePlant(PlantParams(hysteresis_operators=12)).restore(a.state())
