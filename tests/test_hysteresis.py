"""Modified P-I model (eq. 1-3): operators, streaming equals batch, state save/restore."""

import numpy as np
import pytest

from piezo_compensation.core.hysteresis import (
    HysteresisParams,
    ModifiedPrandtlIshlinskii,
    default_thresholds,
    play_operators_batch,
)


def test_thresholds_follow_eq3():
    assert default_thresholds(10) == pytest.approx([i / 10 for i in range(10)])


def test_one_sided_play_operator_lags_rising_and_follows_falling():
    x = np.array([0.0, 0.5, 1.0, 0.8, 0.2, 0.6])
    out, _ = play_operators_batch(x, [0.3])
    # rising: x - r once past r; falling: stays until x comes down to it, then follows x
    assert out[:, 0] == pytest.approx([0.0, 0.2, 0.7, 0.7, 0.2, 0.3])


def _play_recursion(x, thresholds, state):
    """The definition, a sample at a time: what the run-wise batch must equal."""
    r, z = np.asarray(thresholds, float), np.array(state, float)
    out = np.empty((len(x), len(r)))
    for k, xk in enumerate(x):
        z = np.maximum(xk - r, np.minimum(xk, z))
        out[k] = z
    return out, z


@pytest.mark.parametrize('kind', ['loops', 'noise', 'flat', 'one'])
def test_play_operators_by_runs_equal_the_recursion_bit_for_bit(kind):
    rng = np.random.default_rng(5)
    t = np.linspace(0.0, 6.0, 20001)
    x = {'loops': 1.0 + np.sin(2 * np.pi * t) * (0.5 + 0.4 * np.sin(t)),  # minor loops
         'noise': np.cumsum(rng.normal(size=3000)),       # a reversal every sample or two
         'flat': np.r_[np.zeros(5), np.linspace(0, 1, 50), np.ones(5), np.linspace(1, 0.2, 9)],
         'one': np.array([0.4])}[kind]
    r = list(0.9 * (np.arange(16) / 15) ** 2)
    for state in ([0.0] * 16, list(rng.uniform(-1.0, 2.0, 16))):   # also outside [x - r, x]
        want, zf_want = _play_recursion(x, r, state)
        got, zf = play_operators_batch(x, r, state)
        assert np.array_equal(got, want) and np.array_equal(zf, zf_want)


def _model():
    rng = np.random.default_rng(3)
    return HysteresisParams(p1=0.1, p2=1.2, weights=tuple(-0.05 * rng.random(10)),
                            position_scale_m=60e-6, voltage_scale_v=150.0)


def test_streaming_equals_batch_and_state_restores():
    y = 30e-6 + 25e-6 * np.sin(np.linspace(0, 12, 3000)) * np.linspace(1, 0.3, 3000)
    m = ModifiedPrandtlIshlinskii(_model())
    batch, zf = m.evaluate(y)
    stream = np.array([m.step(float(v)) for v in y])
    # same operators exactly; the weighted sum differs only in floating-point order
    assert np.max(np.abs(stream - batch)) < 1e-9
    assert m.state == pytest.approx(zf, abs=0)
    # split the record at a saved state: the second half from that state equals the whole
    m2 = ModifiedPrandtlIshlinskii(_model())
    first, z_mid = m2.evaluate(y[:1500])
    second, _ = m2.evaluate(y[1500:], state=z_mid)
    assert np.array_equal(np.concatenate([first, second]), batch)  # batch vs batch: exact


@pytest.mark.parametrize('bad, reason', [
    (dict(weights=(0.0,) * 9), 'entries'),
    (dict(thresholds=(0.1,) + tuple(default_thresholds(10))[1:]), 'start at 0'),
    (dict(thresholds=(0.0, 0.2, 0.1) + (0.5,) * 7), 'strictly increasing'),
    (dict(p1=float('nan')), 'finite'),
])
def test_invalid_parameters_are_refused_with_a_reason(bad, reason):
    with pytest.raises(ValueError, match=reason):
        HysteresisParams(**bad).validated()


def test_the_inverse_is_increasing_up_to_its_monotonic_limit_and_the_chain_stays_inside():
    """A fitted cubic with p1 < 0 and negative weights folds over; past the fold more
    command gives less voltage, which once wound the PI up to 0 V. The chain clamps the
    inverse's input at 95 % of the fold and stops integrating that way."""
    from piezo_compensation.core.chain import ChainConfig, CompensationChain
    from piezo_compensation.core.hysteresis import monotonic_input_limit_m
    p = HysteresisParams(p1=-0.11, p2=1.16, weights=(0.0, -0.1, -0.06, 0.05, 0.0, -0.24),
                         thresholds=(0.0, 0.1, 0.2, 0.3, 0.4, 0.5), position_scale_m=61e-6)
    lim = monotonic_input_limit_m(p)
    assert 61e-6 < lim < 200e-6
    x = np.linspace(0.0, 2.0 * lim, 4001)
    v, _ = ModifiedPrandtlIshlinskii(p).evaluate(x)           # the major rising branch
    dv = np.diff(v)
    assert np.all(dv[x[1:] < lim] > 0.0) and np.any(dv[x[1:] > 1.05 * lim] < 0.0)
    assert monotonic_input_limit_m(HysteresisParams()) == float('inf')
    chain = CompensationChain(ChainConfig(hysteresis=p, kp=0.2, ki=1000.0,
                                          position_max_m=400e-6))
    for _ in range(20000):                   # 1 s of a reference the stage cannot reach
        chain.step(300e-6, 50e-6)
    assert chain.inverse_clamped == 1
    assert chain.pi.integral < lim             # no wind-up past the clamp
    assert chain.voltage_v > 100.0             # the output stays high, not folded to 0 V
