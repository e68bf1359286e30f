"""The ROS-free ControlLoop: what the compensation node does per sample, tested without ROS.

Sample bookkeeping (duplicates, missed samples), trajectory playback and hand-back to the
setpoint, parameter sets taken whole at a sample boundary (and refused when their voltage
limits exclude the present output), the exception boundary, and a fuzz of parameter sets
against the exact limits in force at every sample, on the simulated plant.
"""

import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from piezo_compensation.core.control_loop import ControlLoop, TrajectorySpec
from piezo_compensation.core.parameters import default_values, settings_from_values
from piezo_sim.plant import PiezoStagePlant, PlantParams

RATE = 20000.0


def _loop(**overrides):
    values = default_values()
    values.update(overrides)
    return ControlLoop(settings_from_values(values))


def test_duplicates_are_not_stepped_and_gaps_are_counted_as_missed():
    loop = _loop()
    assert loop.step(0, 0.0) is not None
    assert loop.step(0, 0.0) is None                    # lockstep: the same sample again
    assert loop.step(5, 0.0).sample_index == 5          # 1..4 never came
    c = loop.counters
    assert (c.samples, c.duplicate_samples, c.missed_samples) == (2, 1, 4)
    assert not loop.fault
    rec = loop.step(0, 0.0)                             # the source restarted from 0
    assert rec.fault and rec.new_fault and 'restarted' in rec.fault_reason


def test_a_trajectory_starts_at_the_next_sample_and_its_end_becomes_the_setpoint():
    loop = _loop()
    loop.step(0, 0.0)
    run = loop.start_trajectory(TrajectorySpec('table', samples=(10e-6, 20e-6, 30e-6)))
    assert run.start_k == 1 and run.n_samples == 3
    refs = [loop.step(k, 0.0).reference_m for k in range(1, 6)]
    assert refs == [10e-6, 20e-6, 30e-6, 30e-6, 30e-6]
    assert loop.setpoint_m == 30e-6 and loop.record.run_id == 0


def test_a_setpoint_right_after_a_run_s_last_sample_is_not_overwritten_by_its_end():
    loop = _loop()
    loop.step(0, 0.0)
    loop.start_trajectory(TrajectorySpec('table', samples=(10e-6, 20e-6, 30e-6)))
    assert [loop.step(k, 0.0).reference_m for k in range(1, 4)] == [10e-6, 20e-6, 30e-6]
    assert loop.set_setpoint(50e-6) == ''         # before the loop stepped past the run
    assert [loop.step(k, 0.0).reference_m for k in range(4, 6)] == [50e-6, 50e-6]
    # during a run a setpoint still gives way to the run's end
    loop.start_trajectory(TrajectorySpec('table', samples=(10e-6, 20e-6)))
    loop.step(6, 0.0)
    loop.set_setpoint(40e-6)
    assert [loop.step(k, 0.0).reference_m for k in range(7, 9)] == [20e-6, 20e-6]


def test_settings_are_taken_whole_at_the_next_sample():
    loop = _loop()
    loop.step(0, 0.0)
    values = default_values()
    values.update({'pi.kp': 0.3, 'pi.ki': 500.0})
    loop.request(settings_from_values(values))
    assert (loop.chain.config.kp, loop.chain.config.ki) == (0.1, 100.0)   # not yet
    loop.step(1, 0.0)
    assert (loop.chain.config.kp, loop.chain.config.ki) == (0.3, 500.0)


def test_an_exception_in_the_step_latches_the_safe_state_and_returns_a_record():
    loop = _loop()
    loop.step(0, 0.0)

    def boom(*_args):
        raise RuntimeError('injected')
    loop.chain.step = boom
    rec = loop.step(1, 0.0)
    assert rec is not None and rec.fault and rec.new_fault and 'injected' in rec.fault_reason
    assert loop.counters.faults == 1


def test_setpoints_that_are_not_positions_are_refused_with_a_reason():
    loop = _loop()
    for bad in (math.nan, math.inf, -math.inf, 1e308, 1.5):
        assert 'rejected' in loop.set_setpoint(bad)
    assert 'rejected' in loop.set_setpoint(10e-6, age_s=5.0)    # stale stamp
    assert loop.set_setpoint(10e-6) == '' and loop.setpoint_m == 10e-6
    assert loop.counters.rejected_setpoints == 6


# vmin stays 0: the safe voltage (0 V) must lie within the limits, validation refuses more.
limit_sets = st.tuples(st.floats(30.0, 150.0), st.floats(1e5, 4e5), st.floats(0.05, 0.3),
                       st.integers(1, 400))


@settings(max_examples=60, deadline=None, database=None, derandomize=True,
          suppress_health_check=list(HealthCheck))
@given(st.lists(limit_sets, min_size=5, max_size=25))
def test_fuzzed_limit_sets_hold_exactly_at_every_sample_on_the_plant(sets):
    """Random voltage ceilings, slew rates and gains requested at random sample boundaries
    while the stage tracks a 10 Hz sine of 10-30 um (up to ~60 V: some ceilings cut below
    the output, and the error stays inside the divergence bound). Every voltage is within
    the limits and the slew of the set in force at its sample (a request is taken at the
    next step); a ceiling below the present output is refused instead of clamping the
    output down in one jump."""
    loop = _loop(**{'pi.kp': 0.1, 'pi.ki': 300.0})
    plant = PiezoStagePlant(PlantParams())
    y = plant.step(0.0).position_m
    lim = loop.settings.chain.limits
    prev, k, tracking = 0.0, 0, 0
    for vmax, slew, kp, n in sets:
        values = default_values()
        values.update({'limits.voltage_max_v': vmax, 'limits.slew_rate_v_per_s': slew,
                       'pi.kp': kp, 'pi.ki': 300.0})
        try:
            loop.request(settings_from_values(values))
            pending = settings_from_values(values).chain.limits
        except ValueError as exc:
            assert 'exclude the present output' in str(exc)
            assert not lim.voltage_min_v <= prev <= vmax
            pending = None                                   # refused: old limits stay
        for i in range(n):
            loop.set_setpoint(20e-6 + 10e-6 * math.sin(2 * math.pi * 10 * k / RATE))
            rec = loop.step(k, y)
            if i == 0 and pending is not None:
                lim = pending
            v = rec.voltage_v
            assert lim.voltage_min_v <= v <= lim.voltage_max_v, (k, v, lim)
            assert abs(v - prev) <= lim.slew_rate_v_per_s / RATE + 1e-9, (k, prev, v, lim)
            tracking += not rec.fault
            prev = v
            y = plant.step(v).position_m
            k += 1
    assert tracking > 0.5 * k, 'the loop faulted: the fuzz would test only the safe ramp'


def test_a_ceiling_below_the_present_output_is_refused_with_a_reason():
    """Lowering limits.voltage_max_v below the output would clamp it down in one jump."""
    loop = _loop()
    plant = PiezoStagePlant(PlantParams())
    y = plant.step(0.0).position_m
    loop.set_setpoint(60e-6)
    for k in range(4000):
        y = plant.step(loop.step(k, y).voltage_v).position_m
    values = default_values()
    values['limits.voltage_max_v'] = 30.0
    with pytest.raises(ValueError, match='exclude the present output'):
        loop.request(settings_from_values(values))
