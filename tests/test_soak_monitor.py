"""The hardware soak's batch monitor: what it counts as a break and as a gap.

The monitor judges the voltage's slew between consecutive samples. Across samples it never
received (a gap in ``first_sample_index``) there is no consecutive pair to judge; a loaded
soak once counted such pairs as breaks. A break inside a contiguous run is still a break.
"""
from types import SimpleNamespace

from piezo_common.flags import FAULT

from piezo_bringup.soak_hardware import BatchMonitor

RATE_HZ = 10000.0                       # one sample's slew: 2e5 V/s / 1e4 Hz = 20 V


def batch(first, volts, flags=0):
    return SimpleNamespace(first_sample_index=first, voltage_v=list(volts),
                           flags=[flags] * len(volts), measured_m=[0.0] * len(volts))


def test_a_jump_across_a_gap_is_a_gap_not_a_break():
    m = BatchMonitor(RATE_HZ)
    m(batch(0, [10.0, 12.0, 14.0]))
    m(batch(100, [90.0, 91.0]))          # 97 samples never seen, 76 V away: not judged
    assert (m.index_gaps, m.samples_missing, m.breaks) == (1, 97, 0)
    assert m.samples == 5


def test_a_jump_inside_contiguous_samples_is_a_break():
    m = BatchMonitor(RATE_HZ)
    m(batch(0, [10.0, 12.0]))
    m(batch(2, [40.0, 41.0]))            # 28 V in one sample, no gap
    m(batch(4, [41.0, float('nan'), 151.0]))
    assert (m.index_gaps, m.breaks) == (0, 3)
    assert any('12.0 -> 40.0 V (sample 2)' in n for n in m.notes)


def test_a_new_loop_process_counting_from_zero_is_neither():
    m = BatchMonitor(RATE_HZ)
    m(batch(0, [100.0, 100.0]))
    m(batch(0, [0.0, 1.0]))              # loop_kill: a new process, a new count
    assert (m.index_gaps, m.breaks) == (0, 0)


def test_a_fault_held_above_zero_is_a_slow_ramp():
    m = BatchMonitor(RATE_HZ)
    m(batch(0, [50.0] * (m.ramp_samples + 1), flags=FAULT))
    assert m.slow_ramps == 1
