"""Lockstep sim + compensation through the graph equals the offline ControlLoop + plant run.

Both cases go through the same ``ControlLoop``; what the graph adds is transport (messages,
parameter services, /clock), which must not change a single number beyond 1e-9.
"""

import numpy as np
import pytest
from rclpy.parameter import Parameter

from conftest import spin_until
from graph_util import Graph
from piezo_compensation.core.control_loop import ControlLoop, TrajectorySpec
from piezo_compensation.core.identification import fit_inverse
from piezo_compensation.core.parameters import (
    default_values,
    hysteresis_values,
    settings_from_values,
)
from piezo_compensation.core.trajectories import generate
from piezo_sim.offline import OfflineStage, run_closed_loop
from piezo_sim.plant import PiezoStagePlant, PlantParams

N = 10_000
RATE = 20000.0


def identified_values():
    """Inverse P-I identified offline from open-loop triangles (non-identity weights), the
    notch on at the plant's resonance and the designed PI gains."""
    unit = generate('triangle', RATE, 0.05, 0.5, 0.5, 20.0)       # 0 -> 1 -> 0
    volts = np.concatenate([peak * unit for peak in (130.0, 90.0)])
    loop = ControlLoop(settings_from_values(default_values()))
    rec = run_closed_loop(PiezoStagePlant(PlantParams()), loop, voltages_v=volts)
    fit = fit_inverse(rec.measured_m[1:], rec.voltage_v[:-1], 'lsq')
    values = hysteresis_values(fit.params)
    values.update({'notch.enabled': True, 'notch.f0_hz': 1878.0, 'notch.zeta1': 0.0426,
                   'notch.zeta2': 0.5, 'pi.kp': 0.2, 'pi.ki': 1000.0})
    return values


@pytest.mark.parametrize('case', ['defaults', 'identified_with_notch'])
def test_graph_equals_offline_over_10000_samples(rclpy_context, case):
    """10 000 samples of a multi-amplitude run: every index once, in order, and position,
    voltage and reference equal to the offline loop's to 1e-9 (reference exactly)."""
    overrides = identified_values() if case != 'defaults' else {}
    if overrides:
        assert max(abs(w) for w in overrides['hysteresis.weights']) > 1e-3, \
            'the identified inverse must not be the identity'
    graph = Graph(rclpy_context, sim=False)
    try:
        if overrides:
            results = graph.comp.set_parameters(
                [Parameter(k, value=v) for k, v in overrides.items()])
            assert all(r.successful for r in results), [r.reason for r in results]
        ref = generate('multi_amplitude', RATE, N / RATE, 20e-6, 30e-6, 10.0)
        # the run is queued before the sim exists, so it starts at sample 0 exactly
        resp = graph.start_trajectory(kind='table', samples=ref.tolist())
        assert resp.success and resp.start_sample_index == 0, resp.message
        graph.start_sim()
        assert graph.spin_until(lambda: len(graph.states) >= N, 120), len(graph.states)
        got = graph.states[:N]
        batches = list(graph.batches)
        sim = graph.sim
    finally:
        graph.close()
    ks = np.array([s.sample_index for s in got])
    assert np.array_equal(ks, np.arange(N)), 'a sample was lost, doubled or reordered'
    # the node's own batches: the same samples, consecutive, 1 message per 200 samples
    bk = np.concatenate([b.first_sample_index + np.arange(len(b.run_id)) for b in batches])
    assert np.array_equal(bk[:N], np.arange(N)) and len(batches[0].run_id) == 200
    for f in ('measured_m', 'voltage_v', 'reference_m', 'error_m'):
        col = np.concatenate([np.asarray(getattr(b, f)) for b in batches])[:N]
        assert np.array_equal(col, [getattr(s, f) for s in got]), f
    values = default_values()
    values.update(overrides)
    loop = ControlLoop(settings_from_values(values))
    off = OfflineStage(PiezoStagePlant(PlantParams()), loop).run_trajectory(
        TrajectorySpec('table', samples=tuple(float(x) for x in ref)))
    meas = np.array([s.measured_m for s in got])
    volt = np.array([s.voltage_v for s in got])
    refs = np.array([s.reference_m for s in got])
    assert np.max(np.abs(meas - off.measured_m)) <= 1e-9 * 1e-6   # 1e-9 of a micrometre
    assert np.max(np.abs(volt - off.voltage_v)) <= 1e-9
    assert np.max(np.abs(refs - off.reference_m)) == 0.0
    assert np.ptp(volt) > 50.0, 'the run must move the stage'
    assert sim.missed_commands == 0 and sim.stale_commands == 0


def test_the_sim_waits_for_a_slow_compensation_node_and_stops_time_when_it_is_gone(
        rclpy_context):
    """A compensation node that is late (here: one command comes 0.5 s late, past
    ``lockstep.command_timeout_s``) is waited for: no command is held in place of a computed
    one, no sample is skipped; one that is gone stops the simulated time, with the reason in
    the sim's ``peer_lost``, until a command comes again."""
    import time

    import rclpy
    graph = Graph(rclpy_context, params=[('lockstep.command_timeout_s', 0.2)])
    try:
        assert graph.spin_until(lambda: len(graph.states) > 200, 60)
        sim, comp = graph.sim, graph.comp
        control = comp._control
        slow = {'left': 1}

        def slow_once(msg):
            if not slow['left']:
                control(msg)
                return
            slow['left'] = 0                      # one step 0.5 s late, as on a loaded
            timer = None                          # machine: its command comes from a timer

            def late():
                timer.cancel()
                control(msg)
            steady = rclpy.clock.Clock(clock_type=rclpy.clock.ClockType.STEADY_TIME)
            timer = comp.create_timer(0.5, late, clock=steady)   # not sim time: it stopped

        comp._control = slow_once
        n0 = len(graph.states)
        assert graph.spin_until(lambda: len(graph.states) > n0 + 400, 60)
        assert slow['left'] == 0
        ks = [s.sample_index for s in graph.states]
        assert ks == list(range(ks[0], ks[0] + len(ks))), 'a sample was skipped or doubled'
        assert sim.late_commands == 1, sim.late_commands
        assert sim.missed_commands == 0 and sim.stale_commands == 0 and not sim.peer_lost
        graph.ex.remove_node(comp)
        t_drain = time.monotonic() + 0.3          # events queued for it drain first (soak)
        spin_until(graph.ex, lambda: time.monotonic() > t_drain, 5.0)
        comp.destroy_node()                       # gone: no command_voltage publisher left
        graph.comp = None
        assert spin_until(graph.ex, lambda: bool(sim.peer_lost), 10.0)
        assert 'compensation node is gone' in sim.peer_lost
        k_stopped = sim.k
        t_end = time.monotonic() + 0.5            # time stays stopped: nothing to wait for
        spin_until(graph.ex, lambda: time.monotonic() > t_end, 5.0)
        assert sim.k == k_stopped and sim.missed_commands == 0
    finally:
        graph.close()


def test_a_command_subscription_that_stops_delivering_does_not_stop_the_clock(rclpy_context):
    """The sim's command subscription stops delivering (seen once when a sim node was made
    anew in a process that had one before: the compensation node latched the new sim's
    sample 0, and the sim never got its command). After ``lockstep.resend_after_s`` the
    sim sends the sample again, from the second time on through a new subscription; the
    compensation node answers the repeated sample with the command it computed for it
    (no second step), and the clock goes on: no sample skipped, none held."""
    graph = Graph(rclpy_context, params=[('lockstep.command_timeout_s', 0.1),
                                         ('lockstep.resend_after_s', 0.2)])
    try:
        assert graph.spin_until(lambda: len(graph.states) > 200, 60)
        sim, comp = graph.sim, graph.comp
        graph.sim._sub_cmd.callback = lambda msg: None      # delivers nothing from now on
        n0 = len(graph.states)
        assert graph.spin_until(lambda: sim.resend.resubscriptions == 1 and
                                len(graph.states) > n0 + 400, 60), (
            sim.resend.resent_samples, sim.resend.resubscriptions, len(graph.states) - n0)
        ks = [s.sample_index for s in graph.states]
        assert ks == list(range(ks[0], ks[0] + len(ks))), 'a sample was skipped or doubled'
        assert sim.resend.resent_samples == 2 and sim.missed_commands == 0 and not sim.peer_lost
        assert comp.loop.counters.duplicate_samples == 2     # answered, not stepped again
        # every sample stepped once (the last one out may be in flight)
        assert sim.k - 1 <= comp.loop.counters.samples <= sim.k
    finally:
        graph.close()
