"""Compensation node behaviours through the running graph (docs/reliability.md A1, B1, C2, C4)."""

import math

import pytest
from piezo_common.ros.qos import DATA_QOS
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import GetParameters, SetParametersAtomically

from piezo_interfaces.msg import Setpoint


def _param(name, value):
    if isinstance(value, bool):
        v = ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=value)
    elif isinstance(value, str):
        v = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=value)
    elif isinstance(value, list):
        v = ParameterValue(type=ParameterType.PARAMETER_DOUBLE_ARRAY, double_array_value=value)
    else:
        v = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)
    return Parameter(name=name, value=v)


def _set(graph, *params):
    return graph.call(SetParametersAtomically, '/compensation/set_parameters_atomically',
                      SetParametersAtomically.Request(parameters=list(params))).result


def _get(graph, *names):
    r = graph.call(GetParameters, '/compensation/get_parameters',
                   GetParameters.Request(names=list(names)))
    return [v.double_value for v in r.values]


def test_setpoint_step_settles_within_1_pct(graph):
    pub = graph.probe.create_publisher(Setpoint, 'setpoint', DATA_QOS)
    graph.spin_until(lambda: graph.probe.count_subscribers('setpoint') > 0, 5)
    pub.publish(Setpoint(position_m=30e-6))
    assert graph.spin_until(lambda: graph.states[-1].reference_m == 30e-6, 10)
    k0 = graph.states[-1].sample_index
    assert graph.spin_until(lambda: graph.states[-1].sample_index > k0 + 4000, 30)
    tail = [s.measured_m for s in graph.states[-1000:]]
    assert max(abs(y - 30e-6) for y in tail) < 0.01 * 30e-6


@pytest.mark.parametrize('params, reason', [
    ([('pi.kp', float('nan'))], 'finite'),
    ([('pi.ki', -5.0)], '>= 0'),
    ([('pi.kp', 'fast')], 'type'),
    ([('hysteresis.weights', [0.0, -0.1])], 'entries'),
    ([('notch.f0_hz', 9500.0)], '0.45'),
    ([('notch.zeta1', 0.0)], '(0, 10]'),
    ([('rate_hz', 1000.0)], 'read-only'),
    ([('lockstep', False)], 'read-only'),
])
def test_bad_updates_are_rejected_with_a_reason_and_old_values_kept(graph, params, reason):
    before = _get(graph, 'pi.kp', 'pi.ki', 'notch.f0_hz')
    res = _set(graph, _param('pi.kp', 0.2), *[_param(n, v) for n, v in params])
    assert not res.successful
    assert reason in res.reason, res.reason
    assert _get(graph, 'pi.kp', 'pi.ki', 'notch.f0_hz') == before   # atomic: kp not taken
    assert graph.comp.loop.chain.config.kp == 0.1


def test_good_update_is_taken_at_a_sample_boundary(graph):
    assert _set(graph, _param('pi.kp', 0.2), _param('pi.ki', 300.0)).successful
    k = graph.states[-1].sample_index
    assert graph.spin_until(lambda: graph.states[-1].sample_index > k + 2, 5)
    assert (graph.comp.loop.chain.config.kp, graph.comp.loop.chain.config.ki) == (0.2, 300.0)
    assert _get(graph, 'pi.kp', 'pi.ki') == [0.2, 300.0]


def test_nan_setpoints_never_change_the_output(graph):
    pub = graph.probe.create_publisher(Setpoint, 'setpoint', DATA_QOS)
    graph.spin_until(lambda: graph.probe.count_subscribers('setpoint') > 0, 5)
    pub.publish(Setpoint(position_m=10e-6))
    assert graph.spin_until(lambda: graph.states[-1].reference_m == 10e-6, 10)
    n = graph.comp.loop.counters.rejected_setpoints
    for i, bad in enumerate((math.nan, math.inf, -math.inf, 1e308, -1e308)):
        # one at a time: the setpoint reader keeps only the latest message (depth 1)
        pub.publish(Setpoint(position_m=bad))
        assert graph.spin_until(
            lambda i=i: graph.comp.loop.counters.rejected_setpoints >= n + i + 1, 10)
    k = graph.states[-1].sample_index
    graph.spin_until(lambda: graph.states[-1].sample_index > k + 500, 10)
    assert all(s.reference_m == 10e-6 for s in graph.states[-500:])
    assert all(math.isfinite(s.voltage_v) and 0 <= s.voltage_v <= 150 for s in graph.states)
    assert graph.comp.loop.counters.rejected_setpoints == n + 5


def test_stopped_displacement_stream_latches_the_safe_state(graph):
    graph.ex.remove_node(graph.sim)           # the stage stops publishing
    sim, graph.sim = graph.sim, None
    assert graph.spin_until(lambda: graph.comp.loop.chain.fault, 2.0)
    sim.destroy_node()                        # after the events queued for it drained
    assert 'displacement stream stopped' in graph.comp.loop.chain.fault_reason
    assert graph.comp.loop.chain.pi.frozen


def test_a_reference_beyond_the_identified_stroke_is_flagged(graph):
    """identify_hysteresis writes the displacement range it fitted; a run or a setpoint
    beyond it is reported (the inverse P-I extrapolates there), one within it is not."""
    assert not _set(graph, _param('hysteresis.identified_min_m', 50e-6),
                    _param('hysteresis.identified_max_m', 10e-6)).successful
    assert _set(graph, _param('hysteresis.identified_min_m', 1e-6),
                _param('hysteresis.identified_max_m', 60e-6)).successful
    within = graph.start_trajectory(kind='sine', amplitude=20e-6, offset=30e-6,
                                    frequency_hz=100.0, duration_s=0.01)
    assert within.success and 'warning' not in within.message, within.message
    beyond = graph.start_trajectory(kind='sine', amplitude=30e-6, offset=37.5e-6,
                                    frequency_hz=100.0, duration_s=0.01)
    assert beyond.success
    assert 'beyond the 1.00-60.00 um the hysteresis was identified over' in beyond.message
    assert '7.50-67.50 um' in beyond.message
    assert graph.comp.outside_identified_range == 1
    pub = graph.probe.create_publisher(Setpoint, 'setpoint', DATA_QOS)
    graph.spin_until(lambda: graph.probe.count_subscribers('setpoint') > 0, 5)
    pub.publish(Setpoint(position_m=65e-6))
    assert graph.spin_until(lambda: graph.comp.outside_identified_range == 2, 10)
    assert graph.comp.loop.setpoint_m == 65e-6             # flagged, not refused


def _identified_hysteresis():
    """The simulated stage's inverse P-I as identify_stage fits it (offline, 20 kHz)."""
    import numpy as np

    from piezo_compensation.core.control_loop import ControlLoop, TrajectorySpec
    from piezo_compensation.core.identification import fit_inverse
    from piezo_compensation.core.parameters import (
        default_values,
        hysteresis_values,
        settings_from_values,
    )
    from piezo_sim.offline import OfflineStage
    from piezo_sim.plant import PiezoStagePlant, PlantParams
    n = 4000
    ph = np.arange(n) / n
    volts = np.concatenate([p * np.where(ph < 0.5, 2 * ph, 2 - 2 * ph)
                            for p in (148.0, 113.8, 79.7, 45.5)])
    rec = OfflineStage(PiezoStagePlant(PlantParams()), ControlLoop(settings_from_values(
        default_values()))).run_trajectory(
            TrajectorySpec('table', samples=tuple(volts.tolist()), open_loop_voltage=True))
    fit = fit_inverse(rec.measured_m[1:], rec.voltage_v[:-1], 'lsq', 10)
    return list(hysteresis_values(fit.params).items())


def _trim_after_motion(rclpy_context, gain_scale, hysteresis):
    """The compensation node's gain trim, switched on by a parameter, as /diagnostics shows
    it after a 7 Hz sine run on a simulated stage of this vibration gain."""
    from diagnostic_msgs.msg import DiagnosticArray

    from graph_util import Graph
    g = Graph(rclpy_context, params=[('vibration.gain_scale', gain_scale), *hysteresis])
    try:
        assert g.spin_until(lambda: len(g.states) > 100)
        assert _set(g, _param('gain_trim.enabled', True)).successful
        seen = []

        def on_diag(msg):
            for st in msg.status:
                kv = {v.key: v.value for v in st.values}
                if st.name.endswith('controller') and 'gain_trim' in kv:
                    seen.append((g.states[-1].sample_index, float(kv['gain_trim'])))
        g.probe.create_subscription(DiagnosticArray, '/diagnostics', on_diag, 10)
        r = g.start_trajectory(kind='sine', amplitude=15e-6, offset=37.5e-6,
                               frequency_hz=7.0, duration_s=0.6)
        assert r.success, r.message
        end = r.start_sample_index + int(0.6 * 20000)
        assert g.spin_until(lambda: seen and seen[-1][0] > end, 60), seen[-3:]
        assert g.comp.loop.gain_trim == pytest.approx(seen[-1][1], rel=1e-5)
        return seen[-1][1]
    finally:
        g.close()


def test_the_gain_trim_reads_a_stronger_stage_through_the_graph(rclpy_context):
    """With the stage's identified model loaded, a stage 10 % stronger reads 10 % more (the
    model's own error on this motion is in both: 1.056 and 1.162 here)."""
    hysteresis = _identified_hysteresis()
    nominal = _trim_after_motion(rclpy_context, 1.0, hysteresis)
    stronger = _trim_after_motion(rclpy_context, 1.1, hysteresis)
    assert 0.97 < nominal < 1.08
    assert stronger / nominal == pytest.approx(1.1, abs=0.015)
