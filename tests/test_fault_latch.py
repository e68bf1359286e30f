"""One fault latch for a stage (piezo_common.fault_latch), alone and held by real parts.

The latch replaces a fault kept by each part and copied between them: every part of a
stage (each axis' driver core and controller) holds the same latch, so a fault latched by
one is every part's in the same instant, and one reset from any part clears it for all.
"""
import math

from piezo_common.fault_latch import FaultLatch, share_one_latch

from piezo_compensation.core.control_loop import ControlLoop
from piezo_compensation.core.parameters import default_values, settings_from_values
from piezo_compensation.core.stage_loop import StageLoop
from piezo_stage_driver.backends.fake import FakeBackend
from piezo_stage_driver.driver_core import DriverConfig, DriverCore


class Part:
    """An owner that counts its hooks."""

    def __init__(self):
        self.latched = self.cleared = 0

    def fault_latched(self):
        self.latched += 1

    def fault_cleared(self):
        self.cleared += 1


def _loop():
    return ControlLoop(settings_from_values(default_values()))


def _core():
    core = DriverCore(DriverConfig(rate_hz=20000.0), FakeBackend(log_limit=None))
    core.configure()
    core.activate()
    return core


def test_a_parts_own_latch_gives_its_own_words():
    latch, p = FaultLatch(), Part()
    latch.join(p, 'driver')
    assert latch.latch(p, 'DAC write failed')
    assert (latch.seen_by(p), latch.stage_reason, p.latched) == \
        ('DAC write failed', 'DAC write failed', 1)
    assert latch.reset() == 'DAC write failed' and not latch.latched and p.cleared == 1


def test_on_a_shared_latch_the_first_reason_stays_and_every_other_part_reads_its_origin():
    latch = FaultLatch(shared=True)
    a, b, c = Part(), Part(), Part()
    for part, label in ((a, 'axis x: driver'), (b, 'axis x: compensation'),
                        (c, 'axis y: driver')):
        latch.join(part, label)
    assert latch.latch(b, 'sensor: 5 non-finite samples in a row')
    assert not latch.latch(c, 'a second fault')           # the first reason stays
    assert latch.seen_by(b) == 'sensor: 5 non-finite samples in a row'
    assert latch.seen_by(a) == latch.seen_by(c) == \
        'axis x: compensation: sensor: 5 non-finite samples in a row'
    assert [p.latched for p in (a, b, c)] == [1, 1, 1] and latch.latches == 1
    # one reset, from whoever: every part's own state for control again
    assert latch.reset().startswith('axis x: compensation: ')
    assert [p.cleared for p in (a, b, c)] == [1, 1, 1]
    assert latch.seen_by(a) == latch.seen_by(b) == ''


def test_a_fault_is_never_dropped_for_want_of_a_reason():
    latch, p = FaultLatch(), Part()
    latch.join(p)
    assert latch.latch(p, '') and latch.latched and 'no reason' in latch.seen_by(p)


def test_a_fault_a_part_held_carries_over_to_the_stages_latch_once():
    """Parts handed back from a loop process each carry their view of one fault: the
    origin (the shortest view) stays the origin; only the unfaulted parts latch anew."""
    core, loop = _core(), _loop()
    core.latch_fault('3 ADC readings in a row rejected')
    loop.latch_fault('driver: 3 ADC readings in a row rejected')
    other_core, other_loop = _core(), _loop()
    before = (core.n.faults, loop.counters.faults)
    latch = share_one_latch([(core, 'axis x: driver'), (loop, 'axis x: compensation'),
                             (other_core, 'axis y: driver'), (other_loop, 'axis y: compensation')])
    assert core.fault_reason == '3 ADC readings in a row rejected'
    assert other_loop.fault_reason == 'axis x: driver: 3 ADC readings in a row rejected'
    assert (core.n.faults, loop.counters.faults) == before       # already in their fault
    assert other_core.n.faults == 1 and other_loop.counters.faults == 1
    assert other_loop.chain.pi.frozen, 'the fault took effect on the part that joined it'
    assert latch is other_core.latch is loop.chain.latch


def test_a_driver_fault_is_the_controllers_in_the_same_sample_and_one_reset_clears_both():
    core, loop = _core(), _loop()
    share_one_latch([(core, 'driver'), (loop, 'compensation')])
    loop.step(0, 0.0)
    core.latch_fault('DAC write failed on 3 samples in a row')
    rec = loop.step(1, 0.0)                 # no copying between them, nothing to wait for
    assert rec.fault and rec.fault_reason == 'driver: DAC write failed on 3 samples in a row'
    assert loop.chain.pi.frozen
    assert loop.counters.faults == core.n.faults == 1
    assert loop.reset_fault() == 'driver: DAC write failed on 3 samples in a row'
    assert not core.fault and not loop.fault and not loop.chain.pi.frozen
    assert core.on_command(10.0, 0.0), 'the core takes commands again after one reset'


def test_a_stage_loop_names_the_axis_and_stops_every_axis_in_the_step():
    loops = [_loop(), _loop(), _loop()]
    stage = StageLoop(('x', 'y', 'z'), loops)
    k = 0
    while not stage.fault and k < 50:        # y's sensor reads NaN until y latches
        recs = stage.step(k, [0.0, math.nan, 0.0], [False] * 3)
        k += 1
    assert stage.fault and recs[1].new_fault
    assert not recs[0].fault and recs[2].fault    # x stepped before y latched, z after
    recs = stage.step(k, [0.0, 0.0, 0.0], [False] * 3)
    assert all(r.fault for r in recs)
    assert stage.fault_reason.startswith('axis y: ')
    assert recs[0].fault_reason == recs[2].fault_reason == stage.fault_reason
    # another view of the same stage (a planner) keeps the one latch
    assert StageLoop(('x', 'y', 'z'), loops).latch is stage.latch
    assert stage.reset_fault() == recs[0].fault_reason and not any(lp.fault for lp in loops)
