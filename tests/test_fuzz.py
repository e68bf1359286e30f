"""Fuzzing the running compensation node with hypothesis (docs/reliability.md A6, C2).

>= 10 000 generated setpoint messages (NaN, inf, huge, subnormal, random stamps) go to the
running node's setpoint callback, 1 000 of them through the topic as well, and >= 1 000
parameter update sets (wrong types, lengths, NaN, unstable gains, unknown names) through
`~/set_parameters_atomically`, while sim and compensation run in lockstep. Afterwards the
invariants are checked on every voltage the node emitted, and the node must still answer.
"""

import math

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from piezo_common.ros.qos import DATA_QOS
from rcl_interfaces.srv import GetParameters, SetParametersAtomically
from rclpy.parameter import Parameter

from graph_util import check_voltages
from piezo_compensation.core.parameters import SPECS, config_from_values
from piezo_interfaces.msg import Setpoint

RATE = 20000.0
N_SETPOINTS = 10_000
N_TOPIC = 1_000
N_PARAM_SETS = 1_200


def fuzz(n):
    return settings(max_examples=n, deadline=None, database=None, derandomize=True,
                    suppress_health_check=list(HealthCheck))

positions = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=True),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 5e-324, -0.0, 0.0, 75e-6,
                     75.0001e-6, -1e-12, 1.0, 1.0000001]),
    st.floats(min_value=-10e-6, max_value=90e-6))
stamps = st.one_of(st.just((0, 0)),                 # the `ros2 topic pub` default: "now"
                   st.tuples(st.integers(0, 2**31 - 1), st.integers(0, 999_999_999)))


def _setpoint(y, stamp):
    m = Setpoint(position_m=y)
    m.header.stamp.sec, m.header.stamp.nanosec = stamp
    return m


def _still_answers(g):
    r = g.call(GetParameters, '/compensation/get_parameters',
               GetParameters.Request(names=['pi.kp', 'rate_hz']))
    assert len(r.values) == 2 and r.values[1].double_value == RATE
    config_from_values(g.comp._values)            # what is in force is a valid set


def test_a6_fuzzed_setpoints_keep_the_invariants(graph):
    g = graph
    n = {'cb': 0, 'topic': 0}
    before = (g.comp.loop.counters.rejected_setpoints, len(g.states))

    @fuzz(N_SETPOINTS)
    @given(positions, stamps)
    def via_callback(y, stamp):
        g.comp._on_setpoint(_setpoint(y, stamp))
        n['cb'] += 1
        g.ex.spin_once(timeout_sec=0.0)
        s = g.comp.loop.setpoint_m
        assert math.isfinite(s) and abs(s) <= 1.0

    k_start = g.states[-1].sample_index
    via_callback()
    assert g.states[-1].sample_index - k_start > 1000, 'the loop did not run while fuzzed'
    pub = g.probe.create_publisher(Setpoint, 'setpoint', DATA_QOS)
    g.spin_until(lambda: g.probe.count_subscribers('setpoint') > 0, 5)

    @fuzz(N_TOPIC)
    @given(positions, stamps)
    def via_topic(y, stamp):
        pub.publish(_setpoint(y, stamp))
        n['topic'] += 1
        g.ex.spin_once(timeout_sec=0.0)

    via_topic()
    k = g.states[-1].sample_index
    assert g.spin_until(lambda: g.states[-1].sample_index > k + 1000, 20)
    _still_answers(g)
    assert check_voltages(g.states) > 1000
    assert max(s.voltage_v for s in g.states) > 10.0, 'the fuzzed setpoints never moved it'
    rejected = g.comp.loop.counters.rejected_setpoints - before[0]
    assert n['cb'] >= N_SETPOINTS and n['topic'] >= N_TOPIC and rejected > 0


def _values_for(spec):
    bad = st.one_of(st.booleans(), st.integers(-10**6, 10**6), st.text(max_size=5),
                    st.floats(allow_nan=True, allow_infinity=True),
                    st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=12))
    d = spec.default
    if isinstance(d, bool):
        good = st.booleans()
    elif isinstance(d, list):
        good = st.lists(st.floats(-2.0, 2.0), min_size=len(d), max_size=len(d))
    elif isinstance(d, float):
        good = st.floats(min_value=d * 0.5 - 1.0, max_value=d * 2.0 + 1.0) if d else \
            st.floats(-1.0, 1.0)
    else:
        good = st.just(d)
    return st.one_of(good, bad)


param_sets = st.lists(
    st.one_of(*[st.tuples(st.just(s.name), _values_for(s)) for s in SPECS],
              st.tuples(st.sampled_from(['no.such', 'pi']), st.floats())),
    min_size=1, max_size=4, unique_by=lambda pair: pair[0])


# Samples between accepting a set and the node stepping with it, as seen by the probe:
# the probe's last received sample lags the node's by what is in flight.
IN_FLIGHT = 300


def _limits(vals):
    return (vals['limits.voltage_min_v'], vals['limits.voltage_max_v'],
            vals['limits.slew_rate_v_per_s'])


def _check_against_limits_in_force(states, switches):
    """Each voltage within the limits of a set that can have been in force at its sample:
    set j (accepted when the probe had seen sample k_j) acts from k_j + 1 at the earliest
    and until k_{j+1} + 1 + IN_FLIGHT at the latest."""
    checked, prev = 0, None
    for s in states:
        i, v = s.sample_index, s.voltage_v
        cands = [lim for j, (k, lim) in enumerate(switches)
                 if k + 1 <= i and (j + 1 == len(switches)
                                    or switches[j + 1][0] + 1 + IN_FLIGHT > i)]
        assert cands, i
        assert math.isfinite(v) and any(lo <= v <= hi for lo, hi, _ in cands), (i, v, cands)
        if prev is not None:
            assert abs(v - prev) <= max(sl for _, _, sl in cands) / RATE + 1e-9, (i, prev, v)
        prev = v
        checked += 1
    return checked


def test_c2_fuzzed_parameter_sets_are_validated_and_the_node_keeps_answering(graph):
    """1 200 fuzzed sets through set_parameters_atomically while the stage tracks a
    setpoint: refused ones say why, the node keeps answering, and every voltage keeps the
    limits in force at its sample (not just the loosest ever accepted)."""
    g = graph
    counts = {'sets': 0, 'accepted': 0}
    switches = [(-1, _limits(g.comp._values))]
    g.probe.create_publisher(Setpoint, 'setpoint', DATA_QOS).publish(Setpoint(position_m=30e-6))
    assert g.spin_until(lambda: g.states[-1].reference_m == 30e-6, 10)
    first = len(g.states)
    cli = g.probe.create_client(SetParametersAtomically,
                                '/compensation/set_parameters_atomically')
    assert cli.wait_for_service(timeout_sec=10)

    @fuzz(N_PARAM_SETS)
    @given(param_sets)
    def update(pairs):
        req = SetParametersAtomically.Request(parameters=[
            Parameter(name, value=v).to_parameter_msg() for name, v in pairs])
        fut = cli.call_async(req)
        assert g.spin_until(fut.done, 10), 'node stopped answering'
        counts['sets'] += 1
        res = fut.result().result
        if res.successful:
            counts['accepted'] += 1
            switches.append((g.states[-1].sample_index, _limits(g.comp._values)))
        else:
            assert res.reason

    update()
    k = g.states[-1].sample_index
    assert g.spin_until(lambda: g.states[-1].sample_index > k + 1000, 20)
    _still_answers(g)
    assert _check_against_limits_in_force(g.states[first:], switches) > 1000
    # the stage was driven while the sets came (not a check of limits on a stage at 0 V):
    # an early accepted set may slow the slew or make a detector trip (the fixed sequence of
    # sets does: a slew rate near 0.5 V/ms and an instability share near 0), after which the
    # safe state holds, so the bound is what the first milliseconds of the ramp reach
    assert max(s.voltage_v for s in g.states[first:]) > 5.0
    assert counts['sets'] >= 1_000 and 0 < counts['accepted'] < counts['sets']
