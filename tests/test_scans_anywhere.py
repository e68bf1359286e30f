"""The scans-anywhere part's wall-clock rows and its wall-clock / lockstep ratio, without the
whole grid (the main job runs it: ``make demo``)."""

import math

from piezo_bringup.scans_anywhere import (
    _wall_clock_scan,
    first_sight,
    wall_clock_over_lockstep,
    wall_clock_over_same_rate,
)
from piezo_bringup.stage_wall_clock import WallClockStage
from piezo_compensation.core.control_loop import ControlLoop
from piezo_compensation.core.parameters import default_values, settings_from_values
from piezo_compensation.core.stage_loop import StageLoop
from piezo_sim.plant import PlantParams
from piezo_sim.stage_plant import StageParams

RATE = 10000.0


def test_a_scan_on_the_wall_clock_loop_is_the_offline_scan_at_its_rate():
    """The simulated stage advances one sample per write, so the wall-clock loop's scan is
    the offline (lockstep-order) scan at the same rate, whatever ticks it missed; a scan
    outside the identified range is left out as offline."""
    values = {**default_values(), 'rate_hz': RATE, 'lockstep': False,
              'hysteresis.identified_min_m': 2e-6, 'hysteresis.identified_max_m': 72e-6}
    loop = ControlLoop(settings_from_values(values), lockstep=False)
    plant = PlantParams(rate_hz=RATE)
    with WallClockStage(StageParams(('x',), (plant,), ((0.0,),), ((0.0,),)),
                        StageLoop(('x',), [loop])) as st:
        row = _wall_clock_scan(st, values, 20.0, 37.5, 10.0, 'modified_pi')
        out = _wall_clock_scan(st, values, 10.0, 2.0, 100.0, 'modified_pi')
    assert row['mode'] == 'wall_clock' and row['model'] == 'modified_pi'
    e = row['first_sight_erms_pct']
    offline = first_sight({**values, 'lockstep': True}, plant, 20.0, 37.5, 10.0, 'modified_pi')
    assert math.isfinite(e) and abs(e / offline['first_sight_erms_pct'] - 1.0) < 0.01, \
        (row, offline)
    assert 'skipped' in out and 'first_sight_erms_pct' not in out, out


def test_the_wall_clock_ratio_pairs_each_scan_with_its_lockstep_row():
    def row(mode, e, pp=10.0, model='generalised'):
        return {'pp_um': pp, 'centre_um': 37.5, 'frequency_hz': 50.0, 'model': model,
                'mode': mode, 'first_sight_erms_pct': e}
    rows = [row('lockstep', 0.2), row('wall_clock', 0.3), row('lockstep', 0.1, 30.0),
            row('wall_clock', 0.25, 30.0), row('wall_clock', 9.0, 60.0),   # no lockstep pair
            row('lockstep', 1.0, model='modified_pi'), row('wall_clock', 5.0, model='modified_pi')]
    assert wall_clock_over_lockstep(rows, 'generalised') == 2.5
    assert wall_clock_over_lockstep(rows, 'modified_pi') == 5.0
    assert wall_clock_over_lockstep(rows[:1], 'generalised') is None


def test_the_same_rate_ratio_divides_each_wall_clock_row_by_its_own_offline_run():
    """The wall clock's share of the ratio: each wall-clock row against the same scan offline
    at its rate (``lockstep_same_rate_erms_pct``), rows without one left out."""
    def row(e, same=None, model='generalised'):
        r = {'pp_um': 10.0, 'centre_um': 37.5, 'frequency_hz': 50.0, 'model': model,
             'mode': 'wall_clock', 'first_sight_erms_pct': e}
        return r if same is None else {**r, 'lockstep_same_rate_erms_pct': same}
    rows = [row(0.3, 0.25), row(0.2, 0.1), row(9.0), row(0.5, 0.5, 'modified_pi'),
            {**row(0.4, 0.1), 'mode': 'lockstep'}]
    assert wall_clock_over_same_rate(rows, 'generalised') == 2.0
    assert wall_clock_over_same_rate(rows, 'modified_pi') == 1.0
    assert wall_clock_over_same_rate(rows[2:3], 'generalised') is None
