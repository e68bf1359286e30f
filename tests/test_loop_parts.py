"""The parts ``ControlLoop`` is composed of, each alone: the run scheduler (runs, their start
queue, the learned tables they leave), the settings mailbox, the settings' own checks, the
record and the counters filled from a chain, and the chain's limit report."""

import math
import threading

import numpy as np

from piezo_compensation.core.chain import CompensationChain
from piezo_compensation.core.loop_runs import TrajectorySpec, prepare_run
from piezo_compensation.core.loop_settings import SettingsMailbox
from piezo_compensation.core.parameters import default_values, settings_from_values
from piezo_compensation.core.run_scheduler import RunScheduler
from piezo_compensation.core.step_record import LoopCounters, StepRecord

SINE = TrajectorySpec('sine', duration_s=0.01, amplitude=5e-6, offset=30e-6,
                      frequency_hz=100.0)


def _settings(**extra):
    return settings_from_values({**default_values(), **extra})


def test_the_scheduler_numbers_queues_and_ends_runs():
    s = _settings()
    runs = RunScheduler()
    a = runs.queue(prepare_run(s, SINE), s, start_k=10, reference_m=30e-6)
    assert (a.run_id, a.start_k, runs.pending, runs.run) == (1, 10, a, None)
    b = runs.queue(prepare_run(s, SINE), s, start_k=20, reference_m=30e-6)
    assert b.run_id == 2 and runs.pending is b          # the latest request wins
    runs.run, runs.pending = b, None                    # what the loop does at sample 20
    runs.end()
    assert runs.run is None and runs.ended_learner is None   # a plain run leaves nothing
    runs.queue(prepare_run(s, SINE), s, 30, 30e-6)
    runs.stop()
    assert runs.run is None and runs.pending is None


def test_a_learning_run_leaves_its_best_table_in_the_store_once():
    s = _settings()
    runs = RunScheduler()
    run = runs.queue(prepare_run(s, SINE, learn=True, periods=2), s, 0, 30e-6)
    runs.run, runs.pending = run, None
    lr = run.learner
    for k in range(run.n_samples):                      # a stage that tracks perfectly
        lr.step(lr.desired_m)
        report = runs.service(k, s.chain.rate_hz)
        assert report is None or report.period == k // lr.n
    key = SINE.period_key(s.chain.rate_hz)
    table = runs.store.get(key)
    assert table is not None and len(table.correction_m) == lr.n
    runs.end()
    runs.service(run.n_samples, s.chain.rate_hz)         # nothing new to store
    assert runs.store.get(key) is table and runs.ended_learner is None
    # as plain data and back
    twin = RunScheduler()
    twin.restore(*runs.snapshot())
    assert twin.next_run_id == runs.next_run_id and twin.store.get(key) == table


def test_the_mailbox_keeps_the_latest_request_and_takes_it_whole():
    s1, s2 = _settings(), _settings(**{'pi.kp': 0.2})
    box = SettingsMailbox()
    assert not box and box.latest(s1) is s1
    box.append(s1)
    box.append(s2)
    assert len(box) == 1 and box.latest(s1) is s2
    assert box.popleft() is s2 and not box
    # many writers, one reader: never more than one pending, never a torn one
    seen = []

    def write():
        for _ in range(2000):
            box.append(s2)
    writers = [threading.Thread(target=write) for _ in range(3)]
    for w in writers:
        w.start()
    while any(w.is_alive() for w in writers):
        if box:
            try:
                seen.append(box.popleft())
            except IndexError:
                pass
    assert len(box) <= 1                                # one slot, whoever wrote last
    if box:
        seen.append(box.popleft())
    assert seen and all(x is s2 for x in seen) and not box


def test_settings_say_why_a_loop_must_not_take_them_and_why_a_setpoint_is_refused():
    s = _settings(**{'limits.voltage_min_v': 10.0, 'safe_voltage_v': 10.0})
    assert s.refusal_for(s.chain.rate_hz, 20.0) == ''
    assert 'exclude the present output 0.000 V' in s.refusal_for(s.chain.rate_hz, 0.0)
    assert s.refusal_for(10000.0, 20.0) == 'rate_hz is read-only'
    assert s.setpoint_refusal(30e-6, 0.0, 0.0) == ''
    assert 'not a finite position' in s.setpoint_refusal(math.nan, 0.0, 1e-6)
    assert 'not a finite position' in s.setpoint_refusal(2.0, 0.0, 1e-6)
    assert 'stamp +5.000 s from now' in s.setpoint_refusal(30e-6, 5.0, 0.0)


def test_the_record_and_the_counters_are_filled_from_the_chain():
    s = _settings(**{'limits.position_max_m': 20e-6})
    chain = CompensationChain(s.chain)
    v = chain.step(30e-6, 10e-6)                        # clamped to 20 um
    rec, counters = StepRecord(), LoopCounters()
    rec.fill(chain, v, None, 10e-6)
    counters.count_limits(chain)
    assert rec.voltage_v == v and rec.reference_m == chain.reference_m == 20e-6
    assert rec.position_limited and rec.run_id == 0 and rec.learned_m == 0.0
    assert counters.position_limited_samples == 1
    assert chain.limit_hit() == 'the reference was clamped to the position limits'
    chain.latch_fault('test')
    assert chain.limit_hit() == 'fault: test'
    assert np.isfinite(rec.error_m)
