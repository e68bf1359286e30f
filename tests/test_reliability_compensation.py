"""Reliability cases of the compensation node not covered elsewhere: A2, A3, A5, B2, B4, C3,
C5, D1, D2, E2, F1 (docs/reliability.md maps every case to its test).

Graph tests run sim + compensation in one process in lockstep; the invariants are checked on
the voltages the compensation node emitted (controller_state = what the sim received).
"""

import math
import subprocess
import sys
import time

import pytest
import rclpy
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from piezo_common.ros.qos import DATA_QOS, DIAG_QOS
from piezo_common.timing import PeriodicSchedule
from rclpy.qos import QoSProfile, ReliabilityPolicy
from test_graph_compensation import _param, _set

from conftest import spin_until
from graph_util import Graph, check_voltages
from piezo_interfaces.msg import Setpoint

RATE = 20000.0


def _graph(ctx, params=()):
    g = Graph(ctx, params=params)
    assert g.spin_until(lambda: len(g.states) > 100)
    g.pub = g.probe.create_publisher(Setpoint, 'setpoint', DATA_QOS)
    g.spin_until(lambda: g.probe.count_subscribers('setpoint') > 0, 5)
    return g


def _fault_after_setpoint(g, target_m, timeout_s=20.0):
    g.pub.publish(Setpoint(position_m=target_m))
    assert g.spin_until(lambda: g.states[-1].reference_m == target_m, 10)
    k0 = g.states[-1].sample_index
    assert g.spin_until(lambda: g.states[-1].fault, timeout_s), 'no fault latched'
    k_fault = next(s.sample_index for s in g.states if s.fault)
    return (k_fault - k0) / RATE


def _rail_dwell_s(states):
    longest = run = 0
    for s in states:
        run = run + 1 if s.voltage_v >= 150.0 or s.voltage_v <= 0.0 and s.reference_m > 1e-6 \
            else 0
        longest = max(longest, run)
    return longest / RATE


def test_b2_adc_pinned_latches_the_safe_state_without_windup(rclpy_context):
    # a 10 um sensor range: a 20 um setpoint drives the ADC into its upper rail
    g = _graph(rclpy_context, [('sensor.gain_m_per_v', 1e-6)])
    try:
        t = _fault_after_setpoint(g, 20e-6)
        assert 'ADC pinned' in g.comp.loop.chain.fault_reason
        assert t < 0.05, f'ADC pinned detected {t * 1e3:.1f} ms after the setpoint (sim time)'
        pi = g.comp.loop.chain.pi
        integral_at_fault = pi.integral
        assert pi.frozen and abs(integral_at_fault) < 20e-6     # no wind-up before the fault
        g.run_samples(2000)
        assert g.states[-1].voltage_v == 0.0
        assert pi.integral == integral_at_fault                 # frozen in the safe state
    finally:
        g.close()


def test_b4_inverted_sensor_is_caught_by_the_divergence_detector(rclpy_context):
    # the pinned-ADC detector is slowed down so the divergence path has to act
    g = _graph(rclpy_context, [('sensor.sign', -1.0), ('adc.saturation_dwell_s', 1.0)])
    try:
        t = _fault_after_setpoint(g, 40e-6)
        assert 'divergence' in g.comp.loop.chain.fault_reason
        dwell = _rail_dwell_s(g.states)
        assert t < 0.1 and dwell < 0.05
        check_voltages(g.states)
    finally:
        g.close()


def test_c3_destabilising_gains_are_detected(rclpy_context):
    g = _graph(rclpy_context)
    try:
        g.pub.publish(Setpoint(position_m=40e-6))
        g.run_samples(4000)
        assert not g.comp.loop.chain.fault
        assert _set(g, _param('pi.kp', 8.0), _param('pi.ki', 1e5)).successful
        k1 = g.states[-1].sample_index
        assert g.spin_until(lambda: g.states[-1].fault, 20), 'instability not detected'
        k_fault = next(s.sample_index for s in g.states if s.fault)
        assert (k_fault - k1) / RATE < 0.05, 'instability detected later than 50 ms (sim time)'
        check_voltages(g.states)
    finally:
        g.close()


def _supervised_offline(kp, ki, ref):
    """The fault reason the control loop latched on the offline plant, or None."""
    from piezo_compensation.core.control_loop import ControlLoop
    from piezo_compensation.core.parameters import default_values, settings_from_values
    from piezo_sim.offline import run_closed_loop
    from piezo_sim.plant import PiezoStagePlant, PlantParams
    values = default_values()
    values.update({'pi.kp': kp, 'pi.ki': ki})
    loop = ControlLoop(settings_from_values(values))
    run_closed_loop(PiezoStagePlant(PlantParams()), loop, references_m=ref)
    return loop.fault_reason or None


@pytest.mark.parametrize('kp, ki', [(1.0, 1000.0), (3.0, 1000.0), (8.0, 1e5), (0.5, 3e4)])
def test_c3_supervisor_flags_unstable_gains_offline(kp, ki):
    """U: the detector on the offline plant holding 40 um with destabilising gains."""
    import numpy as np
    reason = _supervised_offline(kp, ki, np.full(8000, 40e-6))
    assert reason is not None and reason.startswith(('instability', 'divergence')), reason


def test_c3_supervisor_leaves_a_full_step_and_a_100_hz_sine_alone():
    import numpy as np
    t = np.arange(8000) / RATE
    for ref in (np.where(t < 0.05, 0.0, 70e-6), 37.5e-6 + 30e-6 * np.sin(2 * np.pi * 100 * t),
                np.where(t < 0.05, 70e-6, 0.0)):
        assert _supervised_offline(0.1, 1000.0, ref) is None


def test_e2_exception_in_the_control_step_latches_the_safe_state(rclpy_context):
    g = _graph(rclpy_context)
    try:
        g.pub.publish(Setpoint(position_m=30e-6))
        g.run_samples(2000)
        chain = g.comp.loop.chain
        original = chain.step

        def boom(*args):
            chain.step = original
            raise RuntimeError('injected')
        chain.step = boom
        assert g.spin_until(lambda: chain.fault, 5)
        assert 'exception' in chain.fault_reason and 'injected' in chain.fault_reason
        assert g.run_samples(2000)  # still running
        assert g.states[-1].voltage_v == 0.0
    finally:
        g.close()


def test_a2_out_of_range_setpoint_is_clamped_and_flagged(rclpy_context):
    g = _graph(rclpy_context)
    try:
        g.pub.publish(Setpoint(position_m=100e-6))          # limits.position_max_m = 75 um
        assert g.spin_until(lambda: g.states[-1].position_limited, 10)
        assert g.states[-1].reference_m == 75e-6
        g.pub.publish(Setpoint(position_m=-5e-6))
        assert g.spin_until(lambda: g.states[-1].reference_m == 0.0, 10)
        assert g.states[-1].position_limited and g.comp.loop.counters.position_limited_samples > 0
        check_voltages(g.states)
    finally:
        g.close()


def test_a3_stamp_rule_zero_is_now_far_future_and_stale_are_rejected(rclpy_context):
    g = _graph(rclpy_context, [('setpoint.max_age_s', 0.01)])
    try:
        assert g.spin_until(lambda: g.comp.get_clock().now().nanoseconds > 2e8, 30)

        def stamped(ns, y):
            m = Setpoint(position_m=y)
            m.header.stamp = Time(sec=ns // 10**9, nanosec=ns % 10**9)
            return m
        now = g.comp.get_clock().now().nanoseconds
        n0 = g.comp.loop.counters.rejected_setpoints
        # one at a time: the setpoint reader keeps only the latest message (depth 1)
        g.pub.publish(stamped(now + 10 * 10**9, 11e-6))          # 10 s in the future
        assert g.spin_until(lambda: g.comp.loop.counters.rejected_setpoints == n0 + 1, 10)
        g.pub.publish(stamped(now - 10**8, 12e-6))               # 0.1 s old (limit 0.01 s)
        assert g.spin_until(lambda: g.comp.loop.counters.rejected_setpoints == n0 + 2, 10)
        g.pub.publish(Setpoint(position_m=13e-6))                 # zero stamp: "now"
        assert g.spin_until(lambda: g.states[-1].reference_m == 13e-6, 10)
        now = g.comp.get_clock().now().nanoseconds
        g.pub.publish(stamped(now, 14e-6))                        # fresh stamp
        assert g.spin_until(lambda: g.states[-1].reference_m == 14e-6, 10)
        assert g.comp.loop.counters.rejected_setpoints == n0 + 2
    finally:
        g.close()


FLOOD = '''
import sys, time, rclpy
from piezo_common.ros.qos import DATA_QOS
from piezo_interfaces.msg import Setpoint
rclpy.init()
node = rclpy.create_node('setpoint_flood')
pub = node.create_publisher(Setpoint, 'setpoint', DATA_QOS)
t0 = time.monotonic()
while node.count_subscribers('setpoint') == 0 and time.monotonic() - t0 < 10:
    time.sleep(0.01)
msg = Setpoint()
n = 0
t0 = time.monotonic()
while time.monotonic() - t0 < float(sys.argv[1]):
    n += 1
    msg.position_m = 1e-6 + (n % 1000) * 1e-8
    pub.publish(msg)
rate = n / (time.monotonic() - t0)
msg.position_m = 33e-6
for _ in range(20):
    pub.publish(msg)
    time.sleep(0.05)
# Stay up past Fast DDS's 3 s heartbeat: a reliable reader delivers in order, so a sample
# the flood lost on the way holds the later ones back until the writer's heartbeat lets
# the reader learn it is gone. A writer that exits first takes its last samples with it.
time.sleep(4.0)
print(f'{n} {rate:.0f}')
'''


def test_a5_setpoint_flood_latest_wins_and_the_loop_keeps_its_pace(rclpy_context):
    g = _graph(rclpy_context)
    try:
        k0, t0 = g.states[-1].sample_index, time.monotonic()
        g.spin_until(lambda: False, 1.0)
        base_rate = (g.states[-1].sample_index - k0) / (time.monotonic() - t0)
        flood = subprocess.Popen([sys.executable, '-c', FLOOD, '3.0'], stdout=subprocess.PIPE,
                                 text=True)
        assert g.spin_until(lambda: g.states[-1].reference_m > 0.5e-6, 20), 'flood not seen'
        k1, t1 = g.states[-1].sample_index, time.monotonic()
        g.spin_until(lambda: False, 1.5)
        flood_rate = (g.states[-1].sample_index - k1) / (time.monotonic() - t1)
        if not g.spin_until(lambda: g.states[-1].reference_m == 33e-6, 20):
            # seen once in a full CI run before the flood stayed up past the heartbeat (not
            # again in 13 runs alone or under load): say what the loop and the flood did
            out = flood.communicate(timeout=20)[0] if flood.poll() is not None else 'running'
            pytest.fail(f'the last setpoint (33 um) was not taken: reference '
                        f'{g.states[-1].reference_m!r}, sample {k1} -> '
                        f'{g.states[-1].sample_index}, flood rc {flood.poll()}: {out!r}')
        flood.communicate(timeout=20)
        assert g.comp.loop.counters.rejected_setpoints == 0
        # The loop takes the newest setpoint once a sample (ros/polled_reader.py): the flood
        # costs it one take a sample and the middleware's receive thread, not a callback per
        # message. Measured on 2 cores: ~2 480 -> ~1 920 samples/s (the flooding process takes
        # a core); with a callback per message it fell to ~380 (33 on a loaded CI machine).
        # The bound is loose because a shared machine's load changes between the two windows.
        assert flood_rate > 0.3 * base_rate, \
            f'the loop slowed under the flood: {base_rate:.0f} -> {flood_rate:.0f} samples/s'
    finally:
        g.close()


def test_c5_parameter_storm_never_uses_a_torn_set(rclpy_context):
    g = _graph(rclpy_context)
    try:
        chain = g.comp.loop.chain
        a = (0.1, 1000.0, 20e-6)
        b = (0.15, 800.0, 25e-6)
        seen = set()
        c0 = chain.config
        initial = (c0.kp, c0.ki, c0.hysteresis.position_scale_m)
        original = chain.step

        def recording_step(ref, y):
            c = g.comp.loop.chain.config
            seen.add((c.kp, c.ki, c.hysteresis.position_scale_m))
            return original(ref, y)
        chain.step = recording_step
        t_end = time.monotonic() + 1.0
        i = 0
        while time.monotonic() < t_end:
            kp, ki, scale = (a, b)[i % 2]
            res = _set(g, _param('pi.kp', kp), _param('pi.ki', ki),
                       _param('hysteresis.position_scale_m', scale))
            assert res.successful
            i += 1
            g.spin_until(lambda: False, 0.01)
        torn = seen - {a, b, initial}
        assert not torn, torn
        assert {a, b} <= seen
    finally:
        g.close()


def test_d2_overrun_is_counted_and_no_burst_runs():
    period = 1e-3
    s = PeriodicSchedule(period, first_tick_s=period)
    calls = [1e-3, 2e-3, 3e-3, 6.2e-3, 6.3e-3, 7e-3, 8e-3]   # overrun, then a queued burst
    ran = [s.tick(t) for t in calls]
    assert ran == [True, True, True, True, False, True, True]
    assert s.missed(8e-3) == 2 and s.bursts == 1
    p50, p99, pmax = s.lateness.percentiles()
    assert pmax == pytest.approx(0.2e-3, abs=1e-9)


def test_d1_lateness_and_missed_samples_reported_under_cpu_load(rclpy_context):
    from piezo_compensation.compensation_node import CompensationNode
    from piezo_sim.sim_node import SimNode
    args = ['--ros-args', '-p', 'lockstep:=false', '-p', 'rate_hz:=2000.0',
            '-p', 'notch.enabled:=false', '-p', 'notch.f0_hz:=800.0']
    sim = SimNode(context=rclpy_context, cli_args=args)
    comp = CompensationNode(context=rclpy_context, cli_args=args)
    probe = rclpy.create_node('diag_probe', context=rclpy_context)
    diags = []
    probe.create_subscription(DiagnosticArray, '/diagnostics', lambda m: diags.extend(
        st for st in m.status if st.name.endswith('controller')), DIAG_QOS)
    ex = rclpy.experimental.EventsExecutor(context=rclpy_context)
    for n in (sim, comp, probe):
        ex.add_node(n)
    burners = [subprocess.Popen([sys.executable, '-c', 'while True: pass']) for _ in range(2)]
    try:
        assert spin_until(ex, lambda: len(diags) >= 5, 20)
    finally:
        for b in burners:
            b.kill()
            b.wait()
        for n in (sim, comp, probe):
            ex.remove_node(n)
            n.destroy_node()
        ex.shutdown()
    series = [{kv.key: kv.value for kv in d.values} for d in diags]
    vals = series[-1]
    p50, p99, pmax = (float(vals[k]) for k in ('lateness_p50_us', 'lateness_p99_us',
                                                'lateness_max_us'))
    assert 0.0 <= p50 <= p99 <= pmax and pmax > 0.0, (p50, p99, pmax)
    # Every grid point of the 2 kHz timer is either a step or a missed sample: what the
    # load takes from the achieved rate must show up as missed (per 1 s diagnostics period).
    for a, b in zip(series[1:-1], series[2:]):
        stepped = int(b['samples']) - int(a['samples'])
        missed = int(b['missed_samples']) - int(a['missed_samples'])
        assert stepped > 0 and stepped + missed >= 0.9 * 2000.0, (stepped, missed)


def test_f1_incompatible_qos_publisher_is_reported(rclpy_context):
    g = _graph(rclpy_context)
    try:
        best_effort = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
        g.probe.create_publisher(Setpoint, 'setpoint', best_effort)
        assert g.spin_until(lambda: g.comp.qos_watch.events > 0, 10)
    finally:
        g.close()


def test_b3_supervisor_faults_on_k_non_finite_samples_in_a_row():
    from piezo_compensation.core.supervision import LoopSupervisor, SupervisorLimits
    sup = LoopSupervisor(SupervisorLimits(max_bad_samples=5), 1 / RATE)
    assert [sup.measurement(False, False) for _ in range(4)] == [''] * 4
    assert sup.measurement(True, False) == ''                 # a good one resets the count
    reasons = [sup.measurement(False, False) for _ in range(5)]
    assert reasons[:4] == [''] * 4 and 'non-finite' in reasons[4]


def test_b2_rail_noise_at_rest_is_not_a_pinned_adc_at_a_low_rate():
    """A stage at rest at 0 V reads code 0 on ~60 % of its samples (noise around the rail).
    At 2 kHz the 5 ms dwell is 10 samples: the 64-sample floor keeps noise from tripping it,
    while an ADC that really is pinned still faults, after 65 samples (32.5 ms)."""
    import numpy as np

    from piezo_compensation.core.supervision import LoopSupervisor, SupervisorLimits
    from piezo_sim.plant import PiezoStagePlant, PlantParams
    plant = PiezoStagePlant(PlantParams(rate_hz=2000.0))
    flags = [plant.step(0.0).adc_saturated for _ in range(200_000)]       # 100 s at rest
    share = float(np.mean(flags))
    assert 0.4 < share < 0.8
    sup = LoopSupervisor(SupervisorLimits(adc_dwell_s=0.005), 1 / 2000.0)
    assert not any(sup.measurement(True, f) for f in flags)
    sup.reset()
    pinned = [sup.measurement(True, True) for _ in range(70)]
    assert pinned.index('sensor: ADC pinned at a rail') == 64
    fast = LoopSupervisor(SupervisorLimits(adc_dwell_s=0.005), 1 / RATE)   # 20 kHz: 100
    assert [fast.measurement(True, True) for _ in range(101)].index(
        'sensor: ADC pinned at a rail') == 100


def test_c1_unreachable_setpoint_for_10_s_then_reachable_recovers_without_overshoot():
    """U: offline loop, voltage capped at 100 V (~45 um) while 70 um is asked for 10 s, then
    30 um for 0.3 s. Anti-windup holds the integrator near what the cap needs (47.6 um
    here; without the saturation flags it winds up to its 150 um bound), so the stage is
    back within 1 % after 43 ms (113 ms without the flags)."""
    import numpy as np

    from piezo_compensation.core.control_loop import ControlLoop, TrajectorySpec
    from piezo_compensation.core.parameters import default_values, settings_from_values
    from piezo_sim.offline import OfflineStage
    from piezo_sim.plant import PiezoStagePlant, PlantParams
    values = default_values()
    values['limits.voltage_max_v'] = 100.0
    loop = ControlLoop(settings_from_values(values))
    n_stuck, n_after = int(10 * RATE), int(0.3 * RATE)
    ref = np.concatenate([np.full(n_stuck, 70e-6), np.full(n_after, 30e-6)])
    stage = OfflineStage(PiezoStagePlant(PlantParams()), loop)
    loop.start_trajectory(TrajectorySpec('table', samples=tuple(ref)))
    stuck = stage.run(n_stuck)
    integral_stuck = loop.chain.pi.integral
    after = stage.run(n_after).measured_m
    stuck_y = stuck.measured_m[-1]
    undershoot = max(0.0, 30e-6 - after.min())
    settle = np.flatnonzero(np.abs(after - 30e-6) > 0.01 * 30e-6)
    settle_ms = (settle[-1] + 1) / RATE * 1e3 if settle.size else 0.0
    assert stuck.voltage_v.max() <= 100.0
    assert integral_stuck < 0.5 * loop.chain.pi.integral_max, integral_stuck
    assert undershoot < 0.05 * abs(stuck_y - 30e-6)
    assert settle_ms < 60.0, settle_ms          # window 300 ms: a wound-up loop is seen


def test_d2_one_overrun_in_a_running_timer_loop_is_counted_without_a_burst(rclpy_context):
    """G: compensation on its wall-clock timer (2 kHz) against a free-running sim; one step
    takes 2 periods. The missed ticks are counted and no catch-up steps follow it: after
    the overrun, never more steps than grid points have passed (a burst would cram the two
    missed ones in). Gaps alone would not tell: a callback the executor delays by most of a
    period legitimately comes close before the next one on time (a loaded CI machine)."""
    from piezo_compensation.compensation_node import CompensationNode
    from piezo_sim.sim_node import SimNode
    period = 1 / 2000.0
    args = ['--ros-args', '-p', 'lockstep:=false', '-p', 'rate_hz:=2000.0',
            '-p', 'notch.enabled:=false', '-p', 'notch.f0_hz:=800.0']
    sim = SimNode(context=rclpy_context, cli_args=args)
    comp = CompensationNode(context=rclpy_context, cli_args=args)
    ex = rclpy.experimental.EventsExecutor(context=rclpy_context)
    for n in (sim, comp):
        ex.add_node(n)
    try:
        assert spin_until(ex, lambda: comp.loop.counters.samples > 500, 15)
        chain = comp.loop.chain
        original = chain.step
        calls = []
        state = {'overrun_at': None}

        def step(*a):
            now = time.monotonic()
            calls.append(now)
            if state['overrun_at'] is None and len(calls) == 200:
                state['overrun_at'] = now
                time.sleep(2 * period)                     # one 2-period overrun
            return original(*a)
        chain.step = step
        sched = comp._schedule
        assert spin_until(ex, lambda: len(calls) > 600, 15)
        i = calls.index(state['overrun_at'])
        end = calls[i] + 2 * period                       # the overrun's own sleep ends
        assert sched.missed(time.monotonic()) >= 1
        for m in range(i + 1, i + 40):
            grid_points = math.floor((calls[m] - end) / period) + 1
            assert m - i <= grid_points + 1, \
                f'{m - i} steps within {(calls[m] - end) * 1e3:.2f} ms of the overrun: a burst'

    finally:
        for n in (sim, comp):
            ex.remove_node(n)
            n.destroy_node()
        ex.shutdown()
