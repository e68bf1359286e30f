"""Iterative learning control: the update formula, convergence and robustness on the offline
plant, the monitor, discarded periods, the bound, the store and its file, validation."""

import dataclasses
import json
import tracemalloc

import numpy as np
import pytest

from piezo_compensation.core import design
from piezo_compensation.core import feedforward as ffm
from piezo_compensation.core import learning as lrn
from piezo_compensation.core import learning_design as lrd
from piezo_compensation.core.control_loop import ControlLoop, TrajectorySpec
from piezo_compensation.core.models import paper_model
from piezo_compensation.core.notch import NotchParams
from piezo_compensation.core.parameters import default_values, settings_from_values
from piezo_sim.offline import OfflineStage
from piezo_sim.plant import PiezoStagePlant, PlantParams

RATE = 20000.0
SINE_50 = TrajectorySpec('sine', amplitude=20e-6, offset=37.5e-6, frequency_hz=50.0)


@pytest.fixture(scope='module')
def taps():
    return ffm.design_inverse_fir(paper_model(), RATE, preview_samples=80, cutoff_hz=1000.0,
                                  stop_hz=1500.0).taps


def _values(taps, **extra):
    v = default_values()
    v.update({'pi.kp': 0.175, 'pi.ki': 1000.0, 'notch.enabled': True, 'notch.zeta1': 0.0426,
              'two_dof.enabled': True, 'two_dof.fir_taps': list(taps),
              'learning.cutoff_hz': 1400.0})
    v.update(extra)
    return v


def _stage(taps, plant=None, **extra):
    st = OfflineStage(PiezoStagePlant(plant or PlantParams()), ControlLoop(settings_from_values(
        _values(taps, **extra))))
    st.run(200)
    return st


def _erms(st):
    return [r.erms_pct for r in st.learning_reports]


# ---------------------------------------------------------------- the formula
def test_loop_model_is_one_with_two_dof_and_the_closed_loop_without(taps):
    s = settings_from_values(_values(taps))
    f = np.array([1.0, 50.0, 300.0, 900.0])
    assert np.allclose(lrd.loop_response(s.chain, taps, True, f), 1.0)
    # without 2-DOF: T = G C / (1 + G C) with G = 1/F, C = PI * notch (python-control)
    c = design.response(design.pi_tf(0.175, 1000.0, RATE), f) * design.response(
        design.notch_sys(NotchParams(s.chain.notch.f0_hz, 0.0426, s.chain.notch.zeta2),
                         RATE), f)
    g = 1.0 / ffm.frequency_response(taps, f, RATE)
    np.testing.assert_allclose(lrd.loop_response(s.chain, taps, False, f),
                               g * c / (1 + g * c), rtol=1e-9)


def test_one_update_is_q_times_u_plus_gain_l_e():
    """U_{j+1} = Q (U_j + gain L E_j) on the harmonics, by hand, for period 1."""
    n = 64
    rng = np.random.default_rng(1)
    ql = np.zeros(n // 2 + 1, complex)
    ql[:10] = rng.normal(size=10) + 1j * rng.normal(size=10)
    ql[0] = 1.0
    settings = lrn.LearningSettings(gain=0.7, cutoff_hz=1000.0, max_correction_m=1.0)
    u0 = 1e-7 * rng.normal(size=n)
    lr = lrn.PeriodicLearner(1, 'k', np.zeros(n), ql, settings, u0, None, None, (-1.0, 1.0))
    for _period in range(2):               # period 0 is the start transient: not learned
        y = 1e-7 * rng.normal(size=n)
        for i in range(n):
            lr.step(y[i])
        rep = lr.finish_period()
    e = -y
    expect = np.fft.irfft(np.where(ql != 0, np.fft.rfft(u0) + 0.7 * ql * np.fft.rfft(e), 0), n)
    assert rep.updated and rep.period == 1
    np.testing.assert_allclose(lr.u, expect, atol=1e-20)
    assert rep.erms_m == pytest.approx(np.sqrt(np.mean(e ** 2)))


def test_period_samples_must_be_whole_and_periodic():
    assert lrn.period_samples('sine', RATE, 50.0, 0) == 400
    assert lrn.period_samples('table', RATE, 1.0, 123) == 123
    with pytest.raises(ValueError, match='whole number of samples'):
        lrn.period_samples('sine', RATE, 7.0, 0)
    with pytest.raises(ValueError, match='periodic trajectory'):
        lrn.period_samples('noise', RATE, 50.0, 0)


# ---------------------------------------------------------------- on the offline plant
def test_learning_cuts_the_error_of_2dof_tenfold_within_15_periods(taps):
    st = _stage(taps)
    rec = st.run_trajectory(SINE_50, learn=True, periods=15)
    e = _erms(st)
    assert len(e) == 15
    assert e[-1] < 0.1 * e[1]                 # period 1 = 2-DOF alone (period 0 not learned)
    assert e[-1] < 0.05
    assert not rec.fault.any()
    # the table of the run is stored, keyed by the trajectory, with its best period
    stored = st.loop.learning_store.get(SINE_50.period_key(RATE))
    assert stored is not None and len(stored.correction_m) == 400
    assert stored.erms_m == pytest.approx(min(r.erms_m for r in st.learning_reports[1:]))


@pytest.mark.parametrize('gain, freq', [(1.1, 1.0), (0.9, 1.0), (1.0, 1.03), (1.0, 0.97)])
def test_learning_converges_with_a_wrong_model(taps, gain, freq):
    plant = dataclasses.replace(PlantParams(), vibration_gain_scale=gain,
                                vibration_frequency_scale=freq)
    st = _stage(taps, plant)
    rec = st.run_trajectory(SINE_50, learn=True, periods=15)
    e = _erms(st)
    assert e[-1] < 0.15 * e[1], e
    assert all(r.state == 'learning' for r in st.learning_reports[1:]), e
    assert not rec.fault.any()


def test_a_diverging_learning_is_frozen_on_its_best_table_and_stays_in_limits(taps):
    plant = dataclasses.replace(PlantParams(), vibration_gain_scale=1.1)
    st = _stage(taps, plant, **{'learning.gain': 1.99})
    rec = st.run_trajectory(SINE_50, learn=True, periods=15)
    states = [r.state for r in st.learning_reports]
    frozen = [i for i, s in enumerate(states) if s.startswith('frozen')]
    assert frozen, states
    best = min(r.erms_m for r in st.learning_reports[1:frozen[0]])
    after = st.learning_reports[frozen[0] + 1:]
    assert after and all(not r.updated for r in after)
    # the best table plays on: its period error is back near the best one
    assert after[-1].erms_m < 1.5 * best
    assert 0.0 <= rec.voltage_v.min() and rec.voltage_v.max() <= 150.0
    assert not rec.fault.any()


def test_a_setpoint_or_a_parameter_change_discards_the_period(taps):
    st = _stage(taps)
    loop = st.loop
    loop.start_trajectory(SINE_50, learn=True, periods=4)
    st.run(400 + 400 + 100)                  # periods 0, 1 and into 2
    loop.set_setpoint(30e-6)
    st.run(300)
    loop.request(settings_from_values(_values(taps, **{'pi.ki': 900.0})))
    st.run(400)
    states = [r.state for r in st.learning_reports]
    assert states[1] == 'learning'
    assert states[2] == 'discarded: a setpoint message arrived'
    assert states[3] == 'discarded: the parameters changed'
    assert [r.updated for r in st.learning_reports] == [False, True, False, False]


def test_the_correction_is_bounded(taps):
    st = _stage(taps, **{'learning.max_correction_m': 0.2e-6})
    loop = st.loop
    run = loop.start_trajectory(SINE_50, learn=True, periods=6)
    seen = []
    for _ in range(run.n_samples + 1):
        st.run(1)
        seen.append(loop.record.learned_m)
    assert max(abs(x) for x in seen) <= 0.2e-6
    assert max(abs(x) for x in seen) == pytest.approx(0.2e-6)   # it is reached: a real bound


def test_the_next_run_starts_from_the_stored_table_and_replay_keeps_it(taps, tmp_path):
    st = _stage(taps)
    st.run_trajectory(SINE_50, learn=True, periods=10)
    first = _erms(st)
    key = SINE_50.period_key(RATE)
    table = st.loop.learning_store.get(key)
    path = str(tmp_path / 'learned.json')
    assert st.loop.learning_store.save(path) == 1
    # a new loop (a restarted node) loads the file; learning off: it replays the table
    st2 = _stage(taps, **{'learning.enabled': False})
    assert st2.loop.learning_store.load(path, RATE) == 1
    run = st2.loop.start_trajectory(SINE_50, learn=True, periods=3)
    assert run.learner.stored_periods == 10
    st2.run(run.n_samples)
    st2.loop.service_learning()
    replay = _erms(st2)
    # period 0 fades in from the stage at rest (0 m): touching 0 V it may hit the lower
    # limit (discarded: it is never learned from anyway); then the stored table replays
    states = [r.state for r in st2.learning_reports]
    assert states[1:] == ['replay'] * 2 and states[0] in ('replay',
                                                          'discarded: the voltage limit was hit')
    assert replay[1] < 0.3 * first[1]          # far better than 2-DOF alone at once
    assert st2.loop.learning_store.get(key) == table        # replay changes nothing


def test_table_files_are_checked(tmp_path):
    store = lrn.LearningStore()
    store.put(lrn.LearnedTable('k', RATE, (0.0, 1e-9), 1e-9, 3))
    good = tmp_path / 'ok.json'
    store.save(str(good))
    with pytest.raises(ValueError, match='the loop runs at 10000'):
        lrn.LearningStore().load(str(good), 10000.0)
    doc = json.loads(good.read_text())
    doc['tables'][0]['correction_m'][0] = float('nan')
    bad = tmp_path / 'nan.json'
    bad.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match='non-finite'):
        lrn.LearningStore().load(str(bad), RATE)
    other = tmp_path / 'other.json'
    other.write_text('{"a": 1}')
    with pytest.raises(ValueError, match='not a learning table file'):
        lrn.LearningStore().load(str(other), RATE)


# ---------------------------------------------------------------- validation and cost
@pytest.mark.parametrize('name, value, why', [
    ('learning.gain', 0.0, 'learning.gain'), ('learning.gain', 2.0, 'learning.gain'),
    ('learning.cutoff_hz', 0.0, 'learning.cutoff_hz'),
    ('learning.max_periods', 0, 'learning.max_periods'),
    ('learning.max_periods', 1.5, 'whole number'),
    ('learning.max_correction_m', -1e-6, 'learning.max_correction_m')])
def test_bad_learning_parameters_are_refused(name, value, why):
    v = default_values()
    v[name] = value
    with pytest.raises(ValueError, match=why):
        settings_from_values(v)


def test_learning_runs_refuse_what_cannot_be_learned(taps):
    loop = ControlLoop(settings_from_values(_values(taps)))
    for spec, why in ((TrajectorySpec('noise', amplitude=1e-6, offset=30e-6,
                                      frequency_hz=100.0), 'periodic'),
                      (TrajectorySpec('sine', amplitude=1.0, frequency_hz=50.0,
                                      open_loop_voltage=True), 'open-loop'),
                      (TrajectorySpec('sine', amplitude=1e-6, offset=30e-6,
                                      frequency_hz=7.0), 'whole number')):
        with pytest.raises(ValueError, match=why):
            loop.start_trajectory(spec, learn=True)


def test_the_learning_step_allocates_nothing(taps):
    st = _stage(taps)
    run = st.loop.start_trajectory(SINE_50, learn=True, periods=100)
    st.run(10)
    lr = run.learner
    for _ in range(lr.n):           # every slot of the error buffer holds its own float
        lr.step(37.5e-6)
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    for i in range(4000):
        lr.step(37.5e-6 + 1e-9 * (i % 7))
        lr.due = False
    after = tracemalloc.take_snapshot()
    tracemalloc.stop()
    grown = sum(s.size_diff for s in after.compare_to(before, 'filename'))
    assert grown < 2000


# ---------------------------------------------------------------- the loop model at any rate
@pytest.mark.parametrize('n', [50, 161, 400, 1001])
def test_periodic_response_is_the_filter_at_the_bins_of_a_period(n, taps):
    """Folding the taps onto one period and one FFT = the DTFT at the period's harmonics."""
    f = np.fft.rfftfreq(n, 1.0 / RATE)
    np.testing.assert_allclose(ffm.periodic_response(taps, n),
                               ffm.frequency_response(taps, f, RATE), atol=1e-12)


@pytest.fixture(scope='module')
def designed_5khz(tmp_path_factory):
    """design_controller at 5 kHz (a slower loop than hardware.yaml's 10 kHz) on the paper's
    model as an identification returns it (its 1.5 samples of delay, fitted to 2 kHz): PI +
    lead, the 2-DOF inverse, learning.plant_taps and learning.cutoff_hz."""
    import yaml

    from piezo_compensation.tools import design_controller
    from piezo_compensation.tools.param_files import read_parameter_file
    rate = 5000.0
    d = tmp_path_factory.mktemp('design5k')
    model = dataclasses.replace(paper_model(), delay_s=1.5 / rate, valid_max_hz=2000.0)
    (d / 'model.yaml').write_text(yaml.safe_dump(model.to_dict()))
    design_controller.main(['--model', str(d / 'model.yaml'), '--out', str(d / 'design.yaml'),
                            '--rate-hz', '5000', '--ff-cutoff-hz', '250', '--ff-stop-hz',
                            '375', '--feedback', 'best'])
    # the hysteresis identified over the whole stroke at this rate, as identify_stage does
    from piezo_compensation.core.identification import fit_inverse
    from piezo_compensation.core.parameters import hysteresis_values
    n = int(rate / 5.0)
    ph = np.arange(n) / n
    volts = np.concatenate([p * np.where(ph < 0.5, 2 * ph, 2 - 2 * ph)
                            for p in (148.0, 113.8, 79.7, 45.5)])
    rec = OfflineStage(PiezoStagePlant(PlantParams(rate_hz=rate)), ControlLoop(
        settings_from_values({**default_values(), 'rate_hz': rate}))).run_trajectory(
            TrajectorySpec('table', samples=tuple(volts.tolist()), open_loop_voltage=True))
    fit = fit_inverse(rec.measured_m[1:], rec.voltage_v[:-1], 'lsq', 10)
    return {**default_values(), 'rate_hz': rate, 'two_dof.enabled': True,
            **hysteresis_values(fit.params), **read_parameter_file(str(d / 'design.yaml'))}


@pytest.mark.parametrize('f_hz, bound_pct', [(50.0, 0.03), (100.0, 0.1)])
def test_at_5_khz_learning_reaches_the_targets_and_settles_after_each_update(
        designed_5khz, f_hz, bound_pct):
    st = OfflineStage(PiezoStagePlant(PlantParams(rate_hz=5000.0)),
                      ControlLoop(settings_from_values(designed_5khz)))
    st.run(50)
    spec = TrajectorySpec('sine', amplitude=30e-6, offset=37.5e-6, frequency_hz=f_hz)
    rec = st.run_trajectory(spec, learn=True, periods=20)
    e, states = _erms(st), [r.state for r in st.learning_reports]
    assert e[-1] < bound_pct and e[-1] < 0.05 * e[1], e
    assert not rec.fault.any()
    # the loop's answer to a new table lasts longer than 2 % of these short periods: each
    # update is followed by periods that are played and not learned from
    learned = [i for i, r in enumerate(st.learning_reports) if r.updated]
    assert learned and all(states[i + 1].startswith('settling') for i in learned
                           if i + 1 < len(states) and not states[i + 1].startswith('frozen'))


@pytest.mark.parametrize('gain, freq', [(1.1, 1.0), (0.9, 1.0), (1.0, 1.03), (1.0, 0.97)])
def test_at_5_khz_learning_converges_with_a_wrong_model(designed_5khz, gain, freq):
    plant = dataclasses.replace(PlantParams(rate_hz=5000.0), vibration_gain_scale=gain,
                                vibration_frequency_scale=freq)
    st = OfflineStage(PiezoStagePlant(plant), ControlLoop(settings_from_values(designed_5khz)))
    st.run(50)
    # 20 um: with the gain 10 % low, 30 um needs more than 150 V at the top (limit hits)
    spec = TrajectorySpec('sine', amplitude=20e-6, offset=37.5e-6, frequency_hz=100.0)
    st.run_trajectory(spec, learn=True, periods=20)
    e = _erms(st)
    # measured: 0.149 / 0.017 / 0.018 / 0.032 % from 2.7 / 1.4 / 1.1 / 1.3 %
    assert e[-1] < 0.1 * e[1] and e[-1] < 0.2, e
    assert not any(r.state.startswith(('frozen', 'discarded')) for r in st.learning_reports[1:])


def test_long_periods_learn_every_period_short_ones_settle(designed_5khz):
    s = settings_from_values(designed_5khz)
    one_hz = lrd.learning_design(s.chain, s.two_dof_taps, True, 5000, s.learning)
    fifty = lrd.learning_design(s.chain, s.two_dof_taps, True, 100, s.learning)
    assert one_hz.settle_periods == 0 and fifty.settle_periods >= 1
    assert one_hz.transient_samples == fifty.transient_samples <= 0.02 * 5000
    assert 1000.0 < one_hz.cutoff_hz <= s.learning.cutoff_hz


@pytest.mark.parametrize('bad, why', [([0.1, 0.9], 'odd number'),
                                      ([0.0, float('nan'), 1.0], 'finite'),
                                      ([0.01, 0.0, 0.01], 'DC gain')])
def test_plant_taps_are_checked(bad, why):
    with pytest.raises(ValueError, match=why):
        settings_from_values({**default_values(), 'learning.plant_taps': bad})


def test_the_designed_learning_model_is_the_identified_closed_loop(designed_5khz):
    """design_controller's file carries the plant taps and the designed cut, and the loop
    built from it is T = G (C + F) / (1 + G C) with G the model as identified, its delay
    included, and C the lag + PI + lead (+ notch) it chose (python-control)."""
    s = settings_from_values(designed_5khz)
    rate = s.chain.rate_hz
    assert s.learning.has_plant_model and 1000.0 < s.learning.cutoff_hz <= 2000.0
    model = dataclasses.replace(paper_model(), delay_s=1.5 / rate, valid_max_hz=2000.0)
    f = np.array([10.0, 100.0, 700.0, 1500.0])
    g = design.plant_response(model, f, rate)
    c = design.response(design.pi_tf(*s.chain.pi_gains(True), rate), f)   # the lag's gains
    if s.chain.lead_enabled:
        c = c * design.response(design.lead_sys(s.chain.lead, rate), f)
    if s.chain.lag_enabled:
        c = c * design.response(design.lag_sys(s.chain.lag, rate), f)
    if s.chain.notch_enabled:
        c = c * design.response(design.notch_sys(s.chain.notch, rate), f)
    fi = ffm.frequency_response(s.two_dof_taps, f, rate)
    np.testing.assert_allclose(
        lrd.loop_response(s.chain, s.two_dof_taps, True, f, s.learning.plant_taps),
        g * (c + fi) / (1 + g * c), rtol=2e-3)


def test_a_learning_run_starts_no_worse_than_first_sight(taps):
    """Period 0 fades in from the held point (``fade_in_weights``): no start transient, so
    the first periods of a learning run are about as good as the same loop at first sight
    once its own start transient has passed, and later ones better (without the fade the
    first period is the first-sight run's own first period, 1.77 % here)."""
    first_point = float(SINE_50.generate(RATE)[0])
    n = int(RATE / SINE_50.frequency_hz)

    def held():
        st = _stage(taps)
        st.loop.set_setpoint(first_point)
        st.run(4000)
        return st
    st = held()
    rec = st.run_trajectory(dataclasses.replace(SINE_50, duration_s=6 / 50.0))
    e = rec.measured_m - rec.reference_m
    sight = [100 * np.sqrt(np.mean(e[i * n:(i + 1) * n] ** 2)) / 40e-6 for i in range(6)]
    steady = max(sight[1:5])                      # first sight after its start transient
    assert sight[0] > 1.3 * steady                # the kick a run from rest gives
    st = held()
    st.run_trajectory(SINE_50, learn=True, periods=12)
    learned = _erms(st)
    # measured 1.104 / 1.212 % beside 1.159 % (the lag-free learning loop: PI + notch)
    assert max(learned[:2]) < 1.15 * steady, (learned[:3], steady)
    assert max(learned[2:]) < steady and learned[-1] < 0.3 * steady, learned


def test_a_table_at_its_bound_says_so_in_the_period_reports(taps):
    st = _stage(taps, **{'learning.max_correction_m': 5e-9})
    st.run_trajectory(SINE_50, learn=True, periods=4)
    learned = [r.state for r in st.learning_reports if r.updated]
    assert learned and all('correction at its bound (learning.max_correction_m 0.005 um)'
                           in s for s in learned), learned


# ------------------------------------------- observing with the lag, learning without it
@pytest.mark.parametrize('two_dof', [True, False])
def test_the_observed_ratio_turns_the_lag_loops_error_into_the_learning_loops(
        designed_5khz, two_dof):
    """e_learn = (S / S_lag) e_lag for the same periodic reference: with d = 0 the errors
    are (1 - T) R, so the ratio times 1 - T_lag is 1 - T on every learned harmonic."""
    s = settings_from_values(designed_5khz)
    assert s.chain.lag_enabled
    n = 50                                   # 100 Hz at 5 kHz
    ld = lrd.learning_design(s.chain, s.two_dof_taps, two_dof, n, s.learning)
    f = np.fft.rfftfreq(n, 1.0 / s.chain.rate_hz)
    t_lag = lrd.loop_response(s.chain, s.two_dof_taps, two_dof, f, s.learning.plant_taps)
    t = lrd.loop_response(lrd.learning_config(s.chain), s.two_dof_taps, two_dof, f,
                          s.learning.plant_taps)
    keep = ld.filter != 0
    assert ld.observed_ratio is not None and keep[1:].sum() >= 10
    np.testing.assert_allclose(ld.observed_ratio[keep] * (1 - t_lag[keep]), (1 - t[keep]),
                               rtol=1e-3, atol=1e-9)
    # no lag: one loop, nothing to turn
    no_lag = settings_from_values({**designed_5khz, 'lag.enabled': False})
    assert lrd.learning_design(no_lag.chain, no_lag.two_dof_taps, two_dof, n,
                               no_lag.learning).observed_ratio is None


@pytest.fixture(scope='module')
def identified_10khz(tmp_path_factory):
    """identify_stage's offline twin at hardware.yaml's rate (best feedback: lag included)."""
    from piezo_bringup.offline_identification import identify_axis
    values, _ = identify_axis(PlantParams(rate_hz=10000.0),
                              str(tmp_path_factory.mktemp('id10k')), 'best')
    return values


@pytest.mark.parametrize('f_hz', [10.0, 100.0])
def test_a_learning_run_starts_as_first_sight_and_only_improves(identified_10khz, f_hz):
    """Standing on its trajectory, a learning run plays the first-sight loop (the lag in)
    for its first periods: period 1 is a plain run's steady period; from the first update
    on, every period is below it, and within 10 periods it is below 0.02 %."""
    from piezo_bringup.offline_identification import offline_stage
    rate = 10000.0
    spec = TrajectorySpec('sine', amplitude=30e-6, offset=37.5e-6, frequency_hz=f_hz)
    n = int(rate / f_hz)
    st = offline_stage(identified_10khz, PlantParams(rate_hz=rate))
    st.loop.set_setpoint(spec.offset)          # standing where the sine starts
    st.run(int(0.05 * rate))
    # first sight: a plain run's steady period (the lag's tail of its start has decayed)
    rec = st.run_trajectory(dataclasses.replace(spec, duration_s=max(10 * n / rate, 0.2)))
    e = (rec.measured_m - rec.reference_m)[-2 * n:-n]
    first_sight = 100 * float(np.sqrt(np.mean(e ** 2))) / 60e-6
    st.run_trajectory(spec, learn=True, periods=10)
    per = [r.erms_pct for r in st.learning_reports]
    states = [r.state for r in st.learning_reports]
    assert per[1] == pytest.approx(first_sight, rel=0.03), (per, first_sight)
    assert per[0] < 1.05 * first_sight, (per, first_sight)      # faded in from the stand
    assert all(p < per[1] for p in per[2:]), per
    assert min(per[:10]) < 0.02 and per[-1] < 0.02, per
    assert not any(x.startswith(('frozen', 'discarded')) for x in states), states
