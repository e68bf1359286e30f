"""A stage of several axes in one loop (``core.stage_loop``) on the simulated XY stage:
the reliability cases M1-M3 and M5-M7 as unit tests, and the coupling identified and taken
off the slow axis of a raster (``core.coupling``)."""

import dataclasses
import math

import numpy as np
import pytest

from piezo_compensation.core.control_loop import ControlLoop
from piezo_compensation.core.coupling import (
    CouplingModel,
    PairResponse,
    decoupled_periods,
    decoupled_references,
    identify,
    static_share,
)
from piezo_compensation.core.learning import fade_in_weights, faded
from piezo_compensation.core.parameters import default_values, settings_from_values
from piezo_compensation.core.scans import RasterScan
from piezo_compensation.core.stage_loop import StageLoop, StageRun
from piezo_compensation.core.trajectories import generate
from piezo_sim.offline import OfflineStageOfAxes
from piezo_sim.plant import PlantParams
from piezo_sim.stage_plant import StageParams, StagePlant

RATE = 20000.0
AXES = ('x', 'y')


def _stage_params(static: float = 0.02) -> StageParams:
    return StageParams(AXES, (PlantParams(seed=1), PlantParams(seed=2)),
                       ((0.0, 0.5 * static), (static, 0.0)), ((0.0, 0.0), (0.0, 0.0)))


def _offline(params: StageParams | None = None, **overrides: object) -> OfflineStageOfAxes:
    values = {**default_values(), **overrides}
    loops = [ControlLoop(settings_from_values(values)) for _ in AXES]
    return OfflineStageOfAxes(StagePlant(params or _stage_params()), StageLoop(AXES, loops))


def _held(st: OfflineStageOfAxes, x: float = 30e-6, y: float = 30e-6, n: int = 4000) -> None:
    assert st.stage.set_setpoints({'x': x, 'y': y}) == ''
    st.run(n)


def test_m1_an_adc_fault_on_one_axis_brings_every_axis_to_its_safe_voltage() -> None:
    st = _offline()
    _held(st)
    v_before = [loop.chain.limiter.last_v for loop in st.stage.loops]
    assert min(v_before) > 40.0
    k = st.k
    # y's ADC pinned at its rail until the supervisor's dwell runs out
    for _ in range(2000):
        recs = st.stage.step(k, [30e-6, 0.0], [False, True])
        k += 1
        if st.stage.fault:
            break
    assert st.stage.fault_reason.startswith('axis y: ')
    assert all(loop.fault for loop in st.stage.loops)
    assert st.stage.loops[0].fault_reason == st.stage.fault_reason     # x names y
    # every axis ramps within the slew limit to the safe voltage (0 V) and stays there
    volts = {a: [] for a in AXES}
    for _ in range(4000):
        recs = st.stage.step(k, [30e-6, 30e-6], [False, False])
        k += 1
        for a, rec in zip(AXES, recs):
            assert rec is not None
            volts[a].append(rec.voltage_v)
    lim = st.stage.loops[0].chain.config.limits
    for a in AXES:
        v = np.asarray(volts[a])
        assert v[-1] == 0.0
        assert np.abs(np.diff(v)).max() <= lim.slew_rate_v_per_s / RATE + 1e-9
    assert st.stage.faults == 1


def test_m2_one_reset_brings_every_axis_back_bumplessly() -> None:
    st = _offline()
    _held(st)
    st.stage.latch_fault('x', 'DAC write failed 3 times')
    assert st.stage.fault_reason == 'axis x: DAC write failed 3 times'
    assert st.stage.loop('y').fault_reason == 'axis x: DAC write failed 3 times'
    st.run(4000)                                     # both ramp to 0 V
    assert st.stage.reset_fault() == 'axis x: DAC write failed 3 times'
    assert not st.stage.fault and not any(loop.fault for loop in st.stage.loops)
    rec = st.run(20000)                              # 1 s: back to the setpoint
    lim = st.stage.loops[0].chain.config.limits
    for a in AXES:
        assert not rec[a].fault.any()
        assert abs(rec[a].measured_m[-1] - 30e-6) < 0.05e-6
        assert np.abs(np.diff(rec[a].voltage_v)).max() <= lim.slew_rate_v_per_s / RATE + 1e-9


@pytest.mark.parametrize('positions, words', [
    ({'x': 1e-6, 'z': 1e-6}, 'unknown axis z'),
    ({'x': 1e-6}, 'no position for y'),
    ({'x': 1e-6, 'y': math.nan}, 'axis y: nan is not a finite position'),
    ({'x': 1e-6, 'y': 1.0}, 'axis y: 1 m outside'),
])
def test_m3_a_bad_stage_setpoint_moves_no_axis(positions: dict, words: str) -> None:
    st = _offline()
    _held(st, 20e-6, 25e-6, 100)
    reason = st.stage.set_setpoints(positions)
    assert words in reason
    assert [loop.setpoint_m for loop in st.stage.loops] == [20e-6, 25e-6]


def test_m4_a_stage_setpoint_reaches_every_axis_in_the_same_sample() -> None:
    st = _offline()
    _held(st, 20e-6, 20e-6, 100)
    vectors = ({'x': 20e-6, 'y': 40e-6}, {'x': 40e-6, 'y': 20e-6})
    for i in range(200):
        assert st.stage.set_setpoints(vectors[i % 2]) == ''
        recs = st.stage.step(st.k, [20e-6, 20e-6], [False, False])
        st.k += 1
        refs = {a: r.reference_m for a, r in zip(AXES, recs) if r is not None}
        assert refs == vectors[i % 2]


def test_m5_runs_of_different_lengths_or_beyond_the_slew_limit_are_refused_before_moving() -> None:
    st = _offline()
    _held(st, 20e-6, 20e-6, 100)
    with pytest.raises(ValueError, match='different lengths'):
        st.stage.start(StageRun({'x': np.full(10, 20e-6), 'y': np.full(11, 20e-6)}))
    with pytest.raises(ValueError, match="unknown axis 'z'"):
        st.stage.start(StageRun({'x': np.full(10, 20e-6), 'z': np.full(10, 20e-6)}))
    fast = RasterScan('x', 'y', 60e-6, 10e-6, 37.5e-6, 30e-6, 2, 1250.0)
    with pytest.raises(ValueError, match='axis x: .* at most .* Hz fits'):
        st.stage.start(StageRun(fast.generate(RATE), line_rate_hz=1250.0))
    with pytest.raises(ValueError, match='learning axis needs one period'):
        st.stage.start(StageRun({'x': np.full(100, 20e-6), 'y': np.full(100, 20e-6)},
                                learn_axes=('x',), periods=3,
                                learn_tables={'x': np.full(30, 20e-6)}))
    assert all(loop.run is None and loop.runs.pending is None for loop in st.stage.loops)


@pytest.mark.parametrize('two_dof', [False, True])
def test_m6_every_axis_starts_its_run_on_the_same_sample(two_dof: bool) -> None:
    st = _offline(**{'two_dof.enabled': two_dof,
                     'two_dof.fir_taps': [0.1, 0.8, 0.1] if two_dof else [1.0]})
    _held(st, 20e-6, 30e-6, 100)
    tables = {'x': np.linspace(20e-6, 21e-6, 40), 'y': np.linspace(30e-6, 29e-6, 40)}
    first = st.stage.start(StageRun(tables))
    lead = st.stage.lead_in_samples()
    assert lead == (1 if two_dof else 0) and first == st.k + lead
    recs = st.run(lead + 40)
    for a in AXES:
        k = recs[a].sample_index.tolist().index(first)
        np.testing.assert_array_equal(recs[a].reference_m[k:], tables[a])


def test_m6_a_learning_axis_and_a_playing_axis_start_together() -> None:
    st = _offline(**{'two_dof.enabled': True, 'two_dof.fir_taps': [0.1, 0.8, 0.1],
                     'learning.enabled': True})
    scan = RasterScan('x', 'y', 10e-6, 10e-6, 30e-6, 30e-6, 3, 100.0)
    tables = scan.generate(RATE)
    _held(st, tables['x'][0], tables['y'][0], 100)
    first = st.stage.start(StageRun(tables, learn_axes=('x',), periods=3,
                                    learn_tables={'x': scan.one_period(RATE)},
                                    line_rate_hz=100.0))
    x, y = st.stage.loops
    assert x.runs.pending.start_k == first
    assert y.runs.pending.start_k == first - 1          # its one-sample lead-in
    recs = st.run(1 + len(tables['x']))
    k = recs['x'].sample_index.tolist().index(first)
    # the learning axis' first period fades in from its held point (learning.fade_in_weights),
    # then plays its table
    n = scan.period_samples(RATE)
    one = scan.one_period(RATE)
    np.testing.assert_allclose(recs['x'].reference_m[k:k + n],
                               faded(one, fade_in_weights(n), tables['x'][0]), atol=1e-15)
    np.testing.assert_allclose(recs['x'].reference_m[k + n:], tables['x'][n:], atol=1e-15)
    np.testing.assert_array_equal(recs['y'].reference_m[k:], tables['y'])


def test_m7_an_unstable_axis_takes_the_whole_stage_safe() -> None:
    st = _offline()
    _held(st)
    values = {**default_values(), 'pi.kp': 8.0, 'pi.ki': 1e5}
    st.stage.loop('x').request(settings_from_values(values))
    rec = st.run(2000)
    assert st.stage.fault_reason.startswith('axis x: ')
    assert rec['y'].fault[-1]
    k_fault = int(np.argmax(rec['x'].fault))
    assert np.argmax(rec['y'].fault) <= k_fault + 1      # y at most one sample later


def test_the_coupling_identified_from_noise_runs_matches_the_simulated_one() -> None:
    params = _stage_params(0.02)
    runs = {}
    for j, src in enumerate(AXES):
        st = _offline(params, **{'feedback.enabled': False})
        _held(st, 30e-6, 30e-6, 6000)
        noise = generate('noise', RATE, 2.0, 1e-6, 30e-6, 5000.0, seed=3 + j)
        rec = st.run_stage(StageRun({a: noise if a == src else np.full(len(noise), 30e-6)
                                     for a in AXES}))
        runs[src] = {a: rec[a].measured_m for a in AXES}
    model = identify(AXES, runs, RATE)
    m = np.asarray(model.static)
    assert m[1, 0] == pytest.approx(0.02, rel=0.03)
    assert m[0, 1] == pytest.approx(0.01, rel=0.05)
    assert np.diag(m).tolist() == [1.0, 1.0]
    assert {(p.source, p.target) for p in model.pairs} == {('x', 'y'), ('y', 'x')}


def test_static_share_sees_through_creep_and_offset() -> None:
    t = np.arange(40000) / RATE
    rng = np.random.default_rng(0)
    x = rng.standard_normal(40000) * 1e-6
    creep = 2e-7 * (1.0 - np.exp(-t / 0.5))
    assert static_share(x, 5e-6 + 0.03 * x + creep, RATE) == pytest.approx(0.03, rel=1e-3)


def test_decoupled_references_invert_the_static_matrix() -> None:
    model = CouplingModel(AXES, ((1.0, 0.01), (0.02, 1.0)))
    r = {'x': np.linspace(10e-6, 40e-6, 50), 'y': np.full(50, 30e-6)}
    d = decoupled_references(r, model, RATE)
    m = model.matrix()
    np.testing.assert_allclose(m @ np.vstack([d['x'], d['y']]), np.vstack([r['x'], r['y']]),
                               atol=1e-18)
    assert CouplingModel.from_values(model.as_values()) == model
    with pytest.raises(ValueError, match='knows no axis'):
        decoupled_references({'z': np.zeros(3)}, model, RATE)


@pytest.fixture(scope='module')
def tracking_values() -> dict:
    """A loop that tracks this stage: its inverse P-I fitted on open-loop triangles (as
    identify_stage does), the PI gains the design gives it without a notch (kp 0.275,
    ki 1413: GM 7.2 dB on the simulated stage), the identity 2-DOF."""
    from piezo_bringup.offline_identification import offline_stage
    from piezo_bringup.stage_identification import HYSTERESIS_PEAKS_V, voltage_triangles
    from piezo_compensation.core.control_loop import TrajectorySpec
    from piezo_compensation.core.identification import fit_inverse
    from piezo_compensation.core.parameters import hysteresis_values
    v = {**default_values(), 'feedback.enabled': False}
    volts = voltage_triangles(RATE, 20.0, HYSTERESIS_PEAKS_V)
    rec = offline_stage(v, PlantParams(seed=1)).run_trajectory(
        TrajectorySpec('table', samples=tuple(volts.tolist()), open_loop_voltage=True))
    fit = fit_inverse(rec.measured_m[1:], rec.voltage_v[:-1], 'lsq', 10)
    return {**hysteresis_values(fit.params), 'notch.enabled': False, 'pi.kp': 0.275,
            'pi.ki': 1413.0, 'two_dof.enabled': True}


def test_decoupling_takes_the_coupling_off_the_slow_axis_of_a_raster(tracking_values: dict
                                                                     ) -> None:
    """On the simulated stage with 2 % coupling, a loop that tracks (``tracking_values``), a
    10 Hz raster: the slow axis' error from coupling at least 5x smaller with the
    decoupling (the decoupling takes the fast axis' reference for its motion: the better the
    fast axis tracks, the more it takes off)."""
    params = _stage_params(0.02)
    scan = RasterScan('x', 'y', 20e-6, 10e-6, 35e-6, 30e-6, 4, 10.0, slow_shape='ramp')
    tables = scan.generate(RATE)
    model = CouplingModel(AXES, tuple(tuple(r) for r in StagePlant(params).coupling_matrix()))
    slow = {}
    for name, p, dec in (('uncoupled', dataclasses.replace(
            params, static=((0.0, 0.0), (0.0, 0.0))), None), ('coupled', params, None),
                         ('decoupled', params, model)):
        st = _offline(p, **tracking_values)
        _held(st, tables['x'][0], tables['y'][0], 6000)
        rec = st.run_stage(StageRun(tables, decoupling=dec, line_rate_hz=10.0))
        slow[name] = rec['y'].measured_m
    without = np.sqrt(np.mean((slow['coupled'] - slow['uncoupled']) ** 2))
    with_ = np.sqrt(np.mean((slow['decoupled'] - slow['uncoupled']) ** 2))
    assert without > 5 * with_
    assert without > 2e-9       # the coupling is really there (5 nm left by the feedback)


def test_decoupled_periods_are_the_whole_tables_decoupled() -> None:
    """A learning run's decoupling, one period and a ramp, is that of its whole tables: a
    raster's fast axis repeating, its slow axis on a ramp."""
    model = CouplingModel(AXES, ((1.0, 0.015), (0.022, 1.0)))
    n, periods = 200, 5
    scan = RasterScan('x', 'y', 20e-6, 10e-6, 35e-6, 30e-6, periods, 100.0)
    one = {'x': scan.one_period(RATE)}
    one['y'], drift = scan.slow_period(RATE)
    assert len(one['x']) == n
    tables = scan.generate(RATE)
    whole = decoupled_references(tables, model, RATE)
    k = np.arange(n * periods)
    for a, (ff, slope) in decoupled_periods(one, {'y': drift}, model, RATE).items():
        d = drift if a == 'y' else 0.0
        np.testing.assert_allclose(np.tile(ff, periods) + (d + slope) * k, whole[a],
                                   rtol=0, atol=1e-15)
        assert slope != 0.0          # either axis' ramp owes a share to the slow one's


def test_dynamic_decoupling_of_one_period_is_that_of_its_repeats() -> None:
    """The dynamic part of a learning run's decoupling, taken on one period circularly, is
    what the same FFT gives over the period repeated: a repeated table holds only the
    period's harmonics."""
    f = tuple(float(x) for x in np.linspace(0.0, 5000.0, 51))
    rise = tuple(0.02 * (1.0 + 1e-4 * x) * np.exp(-1j * 1e-4 * x) for x in f)
    pairs = (PairResponse('x', 'y', f, rise, (1.0,) * len(f)),
             PairResponse('y', 'x', f, tuple(0.5 * h for h in rise), (1.0,) * len(f)))
    model = CouplingModel(AXES, ((1.0, 0.01), (0.02, 1.0)), pairs)
    n, periods = 400, 3
    t = np.arange(n) / RATE
    one = {'x': 35e-6 + 10e-6 * np.sin(2 * np.pi * 50.0 * t),
           'y': 30e-6 + 5e-6 * np.sign(np.sin(2 * np.pi * 100.0 * t))}
    whole = decoupled_references({a: np.tile(v, periods) for a, v in one.items()}, model,
                                 RATE, dynamic=True, periodic=True)
    static = decoupled_periods(one, {}, model, RATE)
    for a, (ff, slope) in decoupled_periods(one, {}, model, RATE, dynamic=True).items():
        assert slope == 0.0
        np.testing.assert_allclose(np.tile(ff, periods), whole[a], rtol=0, atol=1e-15)
        assert np.max(np.abs(ff - static[a][0])) > 1e-9    # the dynamic part is there


def test_a_decoupled_learning_run_starts_as_the_decoupled_first_sight_loop(
        tracking_values: dict) -> None:
    """Issue 34's rule on a stage: a learning run's first periods play the best first-sight
    loop, the decoupling in it. A 2-axis table learned on the stage with 2 % coupling: its
    period 1 reads what the decoupled run without learning reads, and far below the same
    learning run without decoupling (what the learner did before it took the decoupling:
    Lissajous period 1 at 1.3 / 1.8x first sight)."""
    params = _stage_params(0.02)
    model = CouplingModel(AXES, tuple(tuple(r) for r in StagePlant(params).coupling_matrix()))
    n, periods = 400, 4
    t = np.arange(n) / RATE
    # y holds still: what it reads beyond its sensor noise is x's motion coupled in
    one = {'x': 35e-6 + 10e-6 * np.sin(2 * np.pi * 50.0 * t), 'y': np.full(n, 30e-6)}
    tables = {a: np.tile(v, periods) for a, v in one.items()}
    period_1 = slice(n, 2 * n)
    err = {}
    for name, dec, learn in (('plain', model, False), ('learned', model, True),
                             ('learned_without', None, True)):
        st = _offline(params, **tracking_values, **{'learning.enabled': True})
        _held(st, tables['x'][0], tables['y'][0], 6000)
        run = StageRun(tables, decoupling=dec)
        if learn:
            run = dataclasses.replace(run, learn_axes=AXES, periods=periods, learn_tables=one)
        rec = st.run_stage(run)
        err[name] = {a: float(np.sqrt(np.mean((rec[a].measured_m - tables[a])[period_1] ** 2)))
                     for a in AXES}
        if learn:
            assert [r.period for r in st.learning_reports['y']] == list(range(periods))
    # x tracks its sine as the plain run does; y, 6.5 nm, is near its sensor's noise and
    # still holds period 0's other transient (faded in, not played at once)
    assert err['learned']['x'] == pytest.approx(err['plain']['x'], rel=0.02)
    assert err['learned']['y'] == pytest.approx(err['plain']['y'], rel=0.1)
    assert err['learned_without']['y'] > 3.0 * err['learned']['y']     # 28.6 against 6.8 nm


def test_a_decoupled_learning_run_decouples_only_axes_that_learn() -> None:
    st = _offline(**{'two_dof.enabled': True})
    _held(st, 20e-6, 20e-6, 100)
    model = CouplingModel(AXES, ((1.0, 0.01), (0.02, 1.0)))
    one = np.full(10, 20e-6)
    with pytest.raises(ValueError, match='axis y has a table and does not learn'):
        st.stage.start(StageRun({'x': np.tile(one, 2), 'y': np.full(20, 20e-6)},
                                learn_axes=('x',), periods=2, decoupling=model,
                                learn_tables={'x': one}))


def test_decoupling_needs_the_2dof_feedforward() -> None:
    st = _offline()
    _held(st, 20e-6, 20e-6, 100)
    model = CouplingModel(AXES, ((1.0, 0.01), (0.02, 1.0)))
    with pytest.raises(ValueError, match='two_dof.enabled'):
        st.stage.start(StageRun({'x': np.full(10, 20e-6), 'y': np.full(10, 20e-6)},
                                decoupling=model))
