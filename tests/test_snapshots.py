"""State as a value: a control loop's snapshot is plain data, and the loop rebuilt from it
steps exactly as the original would have, mid-run and mid-learning."""

import copy
import pickle

import numpy as np
import pytest

from piezo_compensation.core import feedforward as ffm
from piezo_compensation.core.control_loop import ControlLoop, TrajectorySpec
from piezo_compensation.core.models import paper_model
from piezo_compensation.core.parameters import default_values, settings_from_values
from piezo_sim.offline import OfflineStage
from piezo_sim.plant import PiezoStagePlant, PlantParams

RATE = 10000.0
SINE_50 = TrajectorySpec('sine', amplitude=20e-6, offset=37.5e-6, frequency_hz=50.0)
# what a snapshot may hold: data classes, never a block of the loop
LIVE_CLASSES = (b'ControlLoop', b'CompensationChain', b'PeriodicLearner', b'TrajectoryRun',
                b'Biquad', b'PIController', b'OutputLimiter', b'LoopSupervisor', b'PreviewFir',
                b'ModifiedPrandtlIshlinskii', b'LearningStore')


@pytest.fixture(scope='module')
def values():
    taps = ffm.design_inverse_fir(paper_model(), RATE, preview_samples=60, cutoff_hz=1000.0,
                                  stop_hz=1500.0).taps
    v = default_values()
    v.update({'rate_hz': RATE, 'pi.kp': 0.2, 'pi.ki': 1200.0, 'notch.enabled': True,
              'notch.f0_hz': 1878.0, 'notch.zeta1': 0.0426, 'lead.enabled': True,
              'lead.zero_hz': 1600.0, 'lead.pole_hz': 4000.0, 'lag.enabled': True,
              'lag.zero_hz': 30.0, 'lag.pole_hz': 1.0, 'two_dof.enabled': True,
              'gain_trim.enabled': True, 'two_dof.fir_taps': list(taps),
              'learning.cutoff_hz': 1400.0})
    return v


def _columns(stage, n):
    rec = stage.run(n)
    return np.column_stack([rec.voltage_v, rec.reference_m, rec.measured_m])


@pytest.mark.parametrize('n_before', [123, 1234, 4567])
def test_a_loop_rebuilt_from_its_snapshot_steps_as_the_original(values, n_before):
    """N samples into a learning run (mid-period, after updates; 123: inside period 0,
    which fades in), snapshot, rebuild; the next M samples of the rebuilt loop, on a copy
    of the plant, equal the original's."""
    loop = ControlLoop(settings_from_values(values))
    stage = OfflineStage(PiezoStagePlant(PlantParams(rate_hz=RATE)), loop)
    stage.run(300)
    run = loop.start_trajectory(SINE_50, learn=True, periods=40)      # 8000 samples
    stage.run(n_before)
    reports_before = len(stage.learning_reports)
    loop.request(settings_from_values(dict(values, **{'pi.kp': 0.21})))   # pending at the cut
    snap = loop.snapshot()
    blob = pickle.dumps(snap)
    assert not [c for c in LIVE_CLASSES if c in blob], 'the snapshot holds live objects'
    twin = OfflineStage(PiezoStagePlant(PlantParams(rate_hz=RATE)),
                        ControlLoop.from_snapshot(pickle.loads(blob)))
    # the same plant state (the stage's constructor stepped its own plant once)
    twin.plant, twin.k, twin._y = copy.deepcopy(stage.plant), stage.k, copy.deepcopy(stage._y)
    m = run.n_samples - n_before + 500     # past the run's end: the table goes to the store
    ours, theirs = _columns(stage, m), _columns(twin, m)
    assert np.max(np.abs(ours - theirs)) <= 1e-12, 'the rebuilt loop stepped differently'
    after = stage.learning_reports[reports_before:]
    assert len(after) > 10 and after == twin.learning_reports, 'the same periods reported'
    assert twin.loop.learning_store.tables.keys() == loop.learning_store.tables.keys()
    assert loop.learning_store.tables, 'the learning run stored its table'


def test_a_snapshot_after_a_fault_rebuilds_the_fault(values):
    loop = ControlLoop(settings_from_values(values))
    stage = OfflineStage(PiezoStagePlant(PlantParams(rate_hz=RATE)), loop)
    loop.set_setpoint(30e-6)
    stage.run(500)
    loop.latch_fault('a test fault')
    stage.run(50)
    twin = ControlLoop.from_snapshot(loop.snapshot())
    assert twin.fault and twin.fault_reason == 'a test fault'
    assert twin.chain.limiter.last_v == loop.chain.limiter.last_v
    assert twin.counters.as_dict() == loop.counters.as_dict()


@pytest.mark.parametrize('decoupled', [False, True])
def test_a_learning_run_on_a_ramp_rebuilt_mid_run_steps_as_the_original(values, decoupled):
    """A raster's slow axis as a learning run: a 200-sample period (a step up) on a ramp of
    one step a period (``PreparedRun.drift_m_per_sample``). Snapshot mid-run, rebuild: the
    same samples; and the run learns (its last periods below its second). ``decoupled``:
    its feedforward tracks an offset per period on a ramp of its own as well (a stage's
    decoupling, ``coupling.decoupled_periods``), which the snapshot carries."""
    from piezo_compensation.core.control_loop import prepare_run
    from piezo_compensation.core.scans import RasterScan
    scan = RasterScan('x', 'y', 10e-6, 10e-6, 30e-6, 30e-6, 30, 50.0)
    one, drift = scan.slow_period(RATE)
    loop = ControlLoop(settings_from_values(dict(values, **{'learning.enabled': True})))
    stage = OfflineStage(PiezoStagePlant(PlantParams(rate_hz=RATE)), loop)
    loop.set_setpoint(float(one[0]))
    stage.run(3000)
    prepared = prepare_run(loop.latest_settings, TrajectorySpec('table', samples=tuple(one)),
                           True, 30)
    from dataclasses import replace
    prepared = replace(prepared, drift_m_per_sample=drift, range_m=10e-6)
    if decoupled:
        offset = -0.02 * (20e-6 + 5e-6 * np.sin(2 * np.pi * np.arange(len(one)) / len(one)))
        prepared = replace(prepared, feedforward_reference_m=one + offset,
                           feedforward_offset_drift_m_per_sample=-0.02 * drift)
    run = loop.start_prepared(prepared)
    assert (run.learner.ff_offset is not None) == decoupled
    stage.run(2345)
    twin = OfflineStage(PiezoStagePlant(PlantParams(rate_hz=RATE)),
                        ControlLoop.from_snapshot(pickle.loads(pickle.dumps(loop.snapshot()))))
    twin.plant, twin.k, twin._y = copy.deepcopy(stage.plant), stage.k, copy.deepcopy(stage._y)
    m = run.n_samples - 2345
    ours, theirs = _columns(stage, m), _columns(twin, m)
    assert np.max(np.abs(ours - theirs)) <= 1e-12
    table = scan.generate(RATE)['y']
    np.testing.assert_allclose(ours[-len(one):, 1], table[-len(one):], atol=1e-15)
    e = [r.erms_pct for r in stage.learning_reports]
    assert len(e) == 30 and max(e[-3:]) < 0.5 * e[1], e
    stage.run(1)                                   # the run has ended: its end is held
    assert loop.setpoint_m == pytest.approx(table[-1], abs=1e-15)
