"""The main job's "scans anywhere" part: first-sight sines of 5 to 60 um peak to peak,
centred low, mid and high in the stroke, at 10, 50 and 100 Hz (offline, lockstep; then on
the wall-clock fast loop at hardware.yaml's rate, ``wall_clock_rows``).

Why: Table 2 is one scan, a 60 um sine around mid-stroke; users scan what their sample
needs, a few micrometres anywhere in the stroke. Each scan here is judged as Table 2 judges
its sines (e_rms, eq. 12, in % of the scan's own span, over the run from 20 % of its
duration on), on the best first-sight loop (2-DOF inverse, best feedback) identified and
designed as ``identify_stage --feedback best`` does (``offline_identification``) with the
paper's modified P-I (eq. 2); then the same loop with only the hysteresis model changed to
the generalised one, whose input map is chosen from minor loops
(``identification.choose_input_map``, docs/design.md §12), so that the two columns differ
by the model alone. Each run
starts with the stage held at the scan's centre, where a sine starts.

Offline, in the graph's lockstep order (``piezo_sim.offline``: the graph equals it to 1e-9
for one axis, ``tests/test_graph_lockstep.py``), at the main job's 20 kHz. A scan the
stroke or the identified range cannot hold is left out with the reason (``skipped``).

    python -m piezo_bringup.scans_anywhere --out results [--quick]
"""

import argparse
import json
import os
import tempfile
import time
from collections.abc import Callable, Iterator
from typing import Any

from piezo_compensation.core import metrics
from piezo_compensation.core.control_loop import TrajectorySpec
from piezo_compensation.core.parameters import (
    hysteresis_values,
    identified_range_m,
    outside_identified_range,
)
from piezo_sim.plant import PlantParams

from .experiments import sine_duration_s
from .offline_identification import identify_axis, identify_hysteresis_offline, offline_stage
from .stage_scans import WALL_CLOCK_RATE_HZ

RATE_HZ = 20000.0
PP_UM = (5.0, 10.0, 30.0, 60.0)
FREQUENCIES_HZ = (10.0, 50.0, 100.0)
STROKE_USED_UM = (5.0, 70.0)        # scans are centred so that they stay inside this
HOLD_S = 0.05                       # at the scan's centre before it starts
MODELS = ('modified_pi', 'generalised')   # the paper's eq. 2, then the new one
NEW_MODEL = 'generalised'
MODE = 'lockstep'


def scan_grid(quick: bool = False) -> Iterator[tuple[float, float, float]]:
    """(peak to peak [um], centre [um], frequency [Hz]) of every scan: centred low, mid and
    high inside ``STROKE_USED_UM``; the 60 um scan only mid-stroke (low and high are
    within 2.5 um of it)."""
    lo, hi = STROKE_USED_UM
    mid = 37.5
    for pp in ((10.0, 60.0) if quick else PP_UM):
        centres = (mid,) if pp >= 60.0 else (lo + pp / 2, mid, hi - pp / 2)
        for c in centres:
            for f in ((100.0,) if quick else FREQUENCIES_HZ):
                yield pp, c, f


def first_sight(values: dict[str, Any], plant: PlantParams, pp_um: float, centre_um: float,
                f_hz: float, model: str = NEW_MODEL) -> dict[str, Any]:
    """One scan at first sight, on a fresh offline stage: its row of the table (or why it
    was skipped)."""
    st = offline_stage(values, plant)
    amp, centre = 0.5 * pp_um * 1e-6, centre_um * 1e-6
    row = {'pp_um': pp_um, 'centre_um': centre_um, 'frequency_hz': f_hz, 'model': model,
           'mode': MODE}
    outside = outside_identified_range((centre - amp, centre + amp),
                                       identified_range_m(values))
    if outside:
        return {**row, 'skipped': outside}
    st.loop.set_setpoint(centre)
    st.run(int(HOLD_S * plant.rate_hz))
    limited0 = st.loop.counters.saturated_samples + st.loop.counters.slew_limited_samples
    dur = sine_duration_s(f_hz, quick=False)
    rec = st.run_trajectory(TrajectorySpec('sine', duration_s=dur, amplitude=amp,
                                           offset=centre, frequency_hz=f_hz))
    return _judged(row, rec, st.loop, limited0)


def _judged(row: dict[str, Any], rec: Any, loop: Any, limited0: int) -> dict[str, Any]:
    """``row`` with the scan's first-sight e_rms (eq. 12, from 20 % of the run on), or why
    it is left out: a fault, or the voltage or slew limit hit after ``limited0``."""
    c = loop.counters
    if rec.fault.any():
        return {**row, 'skipped': f'fault: {loop.fault_reason}'}
    if c.saturated_samples + c.slew_limited_samples > limited0:
        return {**row, 'skipped': 'the voltage or slew limit was hit (the stroke cannot '
                                  'follow it)'}
    k0 = int(0.2 * len(rec.measured_m))
    return {**row, 'first_sight_erms_pct': metrics.e_rms_pct(rec.measured_m[k0:],
                                                             rec.reference_m[k0:])}


def wall_clock_rows(quick: bool, progress: Callable[[str], None]
                    ) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Every scan of the grid on the wall-clock fast loop (``stage_wall_clock``: a
    ``FastLoop`` in a thread against the simulated stage, through a ``DriverCore``) at
    hardware.yaml's rate, identified and designed for that rate, both models; the rows and
    the loop's timing over all of them. Each scan on a fresh stage and loop, as each
    lockstep row: run one after another on one stage, a scan at the top of the stroke
    read up to 1.6x worse than from a fresh start after the scans before it, in either
    mode (the stage's and the model's history), which set beside the fresh lockstep rows
    made the wall clock look worse than it is. Each row also carries
    ``lockstep_same_rate_erms_pct``: the same scan offline at that rate, fresh as well
    (``wall_clock_over_same_rate``)."""
    plant = PlantParams(rate_hz=WALL_CLOCK_RATE_HZ)
    with tempfile.TemporaryDirectory() as folder:
        paper_values, _ = identify_axis(plant, folder, 'best')
    fit, _ = identify_hysteresis_offline(plant, 'generalised')
    by_model = {'modified_pi': paper_values,
                'generalised': {**paper_values, **hysteresis_values(fit.params)}}
    rows: list[dict[str, Any]] = []
    timing: dict[str, Any] = {}
    for model in MODELS:
        values = {**by_model[model], 'lockstep': False}
        totals = _TickTotals()
        for pp, c, f in scan_grid(quick):
            row = _fresh_wall_clock_scan(plant, values, pp, c, f, model, totals)
            if 'first_sight_erms_pct' in row:
                same = first_sight(by_model[model], plant, pp, c, f, model)
                if 'first_sight_erms_pct' in same:
                    row['lockstep_same_rate_erms_pct'] = same['first_sight_erms_pct']
            rows.append(row)
        timing[model] = totals.figures()
        progress(f'wall clock, {model}: {len(rows)} rows, '
                 f"{timing[model]['missed_pct']:.2f} % of the ticks missed")
    return rows, timing


class _TickTotals:
    """The wall-clock loop's timing over several stages: counts summed, the worst tick
    cost and CPU share kept, the mean tick cost weighted by ticks."""

    SUMMED = ('ticks', 'missed', 'run_ticks', 'run_missed', 'overruns', 'exceptions')

    def __init__(self) -> None:
        self.sums = dict.fromkeys(self.SUMMED, 0)
        self.worst: dict[str, float] = {}
        self.cost_s = 0.0
        self.stages = 0

    def add(self, t: dict[str, Any]) -> None:
        for k in self.SUMMED:
            self.sums[k] += t.get(k, 0)
        for k in ('tick_cost_max_us', 'loop_cpu_max_pct'):
            if k in t:
                self.worst[k] = max(self.worst.get(k, 0.0), t[k])
        self.cost_s += t.get('tick_cost_mean_us', 0.0) * t.get('ticks', 0)
        self.stages += 1

    def figures(self) -> dict[str, Any]:
        n = self.sums['ticks']
        return {**self.sums, **self.worst, 'stages': self.stages,
                'missed_pct': 100.0 * self.sums['missed'] / max(1, n + self.sums['missed']),
                'tick_cost_mean_us': self.cost_s / max(1, n)}


def _fresh_wall_clock_scan(plant: PlantParams, values: dict[str, Any], pp_um: float,
                           centre_um: float, f_hz: float, model: str,
                           totals: _TickTotals) -> dict[str, Any]:
    """``_wall_clock_scan`` on a new stage and loop, 10 ms at rest first (as
    ``offline_stage``); its timing into ``totals``."""
    from piezo_compensation.core.control_loop import ControlLoop
    from piezo_compensation.core.parameters import settings_from_values
    from piezo_compensation.core.stage_loop import StageLoop
    from piezo_sim.stage_plant import StageParams

    from .stage_wall_clock import PER_RUN_CALIBRATION_S, WallClockStage
    loop = ControlLoop(settings_from_values(values), lockstep=False)
    params = StageParams(('x',), (plant,), ((0.0,),), ((0.0,),))
    with WallClockStage(params, StageLoop(('x',), [loop]),
                        calibration_s=PER_RUN_CALIBRATION_S) as st:
        st.run(int(0.01 * plant.rate_hz))
        row = _wall_clock_scan(st, values, pp_um, centre_um, f_hz, model)
        totals.add(st.timing())
    return row


def _wall_clock_scan(st: Any, values: dict[str, Any], pp_um: float, centre_um: float, f_hz: float,
                     model: str) -> dict[str, Any]:
    """``first_sight`` on the wall-clock loop ``st`` (one axis, ``x``)."""
    amp, centre = 0.5 * pp_um * 1e-6, centre_um * 1e-6
    rate = st.stage.rate_hz
    row = {'pp_um': pp_um, 'centre_um': centre_um, 'frequency_hz': f_hz, 'model': model,
           'mode': 'wall_clock'}
    outside = outside_identified_range((centre - amp, centre + amp),
                                       identified_range_m(values))
    if outside:
        return {**row, 'skipped': outside}
    loop = st.stage.loops[0]
    st.call(lambda: loop.reset_fault() if loop.fault else None)
    st.call(lambda: loop.set_setpoint(centre))
    st.run(int(HOLD_S * rate))
    c = loop.counters
    limited0 = c.saturated_samples + c.slew_limited_samples
    rec = st.run_one_axis('x', TrajectorySpec('sine', duration_s=sine_duration_s(f_hz, False),
                                              amplitude=amp, offset=centre,
                                              frequency_hz=f_hz))['x']
    return _judged(row, rec, loop, limited0)


def worst_pct(rows: list[dict[str, Any]], model: str = NEW_MODEL) -> dict[str, Any]:
    """``worst_pct.<mode>.<frequency_hz>``: the worst first sight of each frequency with
    ``model``."""
    out: dict[str, Any] = {}
    for r in rows:
        if 'first_sight_erms_pct' not in r or r['model'] != model:
            continue
        f = f"{r['frequency_hz']:g}"
        by_f = out.setdefault(r['mode'], {})
        by_f[f] = max(by_f.get(f, 0.0), r['first_sight_erms_pct'])
    return out


TARGET_PCT = {'10': 0.04, '50': 0.25, '100': 0.5}     # every scan at first sight
WALL_CLOCK_RATIO_TARGET = 1.5          # wall clock over lockstep, every scan


def wall_clock_over_same_rate(rows: list[dict[str, Any]], model: str) -> float | None:
    """The largest ratio of a scan's wall-clock e_rms to the same scan's offline lockstep
    run at the wall clock's own rate (None: no pair): the wall clock's share of
    ``wall_clock_over_lockstep``, the sample rate's taken out."""
    ratios = [r['first_sight_erms_pct'] / r['lockstep_same_rate_erms_pct'] for r in rows
              if r['model'] == model and r['mode'] == 'wall_clock'
              and 'first_sight_erms_pct' in r and 'lockstep_same_rate_erms_pct' in r]
    return max(ratios) if ratios else None


def wall_clock_over_lockstep(rows: list[dict[str, Any]], model: str) -> float | None:
    """The largest ratio of a scan's wall-clock e_rms to its lockstep one (None: no pair)."""
    lock = {(r['pp_um'], r['centre_um'], r['frequency_hz']): r['first_sight_erms_pct']
            for r in rows if r['model'] == model and r['mode'] == 'lockstep'
            and 'first_sight_erms_pct' in r}
    ratios = [r['first_sight_erms_pct'] / lock[key] for r in rows
              if r['model'] == model and r['mode'] == 'wall_clock' and 'first_sight_erms_pct' in r
              and (key := (r['pp_um'], r['centre_um'], r['frequency_hz'])) in lock]
    return max(ratios) if ratios else None


def summary_lines(section: dict[str, Any]) -> list[str]:
    """The printed summary's lines: the worst scan of each frequency against its target."""
    if 'rows' not in section:
        return [f"scans anywhere: NOT COMPLETE: {section.get('error', 'no rows')}"]
    out = []
    for model, worst in section['worst_pct_by_model'].items():
        for mode, by_f in worst.items():
            rows = [r for r in section['rows'] if r['model'] == model and r['mode'] == mode]
            done = [r for r in rows if 'first_sight_erms_pct' in r]
            cells = []
            for f, w in by_f.items():
                mark = 'met' if w <= TARGET_PCT[f] else 'missed'
                cells.append(f'{f} Hz {w:.3g} % (target {TARGET_PCT[f]:g}, {mark})')
            out.append(f'scans anywhere ({model}, {mode}, {len(done)} scans 5-60 um p-p, '
                       'worst first sight): ' + ', '.join(cells)
                       + (f'; {len(rows) - len(done)} left out' if len(done) < len(rows)
                          else ''))
    for model, ratio in section.get('wall_clock_over_lockstep_max', {}).items():
        if ratio is not None:
            mark = 'met' if ratio <= WALL_CLOCK_RATIO_TARGET else 'missed'
            same = section.get('wall_clock_over_same_rate_max', {}).get(model)
            out.append(f'scans anywhere ({model}): wall clock / lockstep, worst scan '
                       f'{ratio:.2f}x (target {WALL_CLOCK_RATIO_TARGET:g}x, {mark})'
                       + ('' if same is None else
                          f"; against lockstep at the wall clock's own rate "
                          f"({section['wall_clock']['rate_hz']:g} Hz) {same:.2f}x"))
    return out


def md_lines(section: dict[str, Any]) -> list[str]:
    """report.md's tables, one per mode (lockstep, wall clock): one row per scan size and
    centre, one column per frequency."""
    if 'rows' not in section:
        return []
    lines = ['', f"## Scans anywhere (first sight, {section['rate_hz']:g} Hz lockstep"
             + (f", and the wall-clock fast loop at {section['wall_clock']['rate_hz']:g} Hz"
                if 'wall_clock' in section else '') + ')', '',
             "e_rms in % of each scan's own span, the best first-sight loop "
             f"({section['feedback']}), each cell the paper's model / the generalised one "
             '(docs/design.md §12); figure `figures/scans_anywhere.png`. Held-out minor '
             'loops: ' + ', '.join(f'{m} {x:.2f} %' for m, x in
                                    section['minor_loop_validation_pct'].items())
             + ' of their span (sigma_h ' + ', '.join(
                 f'{m} {x:.3f} %' for m, x in section['sigma_h_pct'].items()) + ').']
    for mode in ('lockstep', 'wall_clock'):
        rows = [r for r in section['rows'] if r['mode'] == mode]
        if rows:
            lines += ['', f'### {mode}', ''] + _table(rows, list(section['worst_pct_by_model']))
    lines.append('')
    lines.append('Targets (every scan): ' + ', '.join(f'{f} Hz <= {t:g} %'
                                                      for f, t in TARGET_PCT.items())
                 + '. ' + ' '.join(summary_lines(section)))
    return lines


def _table(rows: list[dict[str, Any]], models: list[str]) -> list[str]:
    freqs = sorted({r['frequency_hz'] for r in rows})
    lines = ['| p-p [um] | centre [um] | ' + ' | '.join(f'{f:g} Hz' for f in freqs) + ' |',
             '|---|---|' + '---|' * len(freqs)]
    for pp, c in sorted({(r['pp_um'], r['centre_um']) for r in rows}):
        cells = []
        for f in freqs:
            per = []
            for m in models:
                r = next(x for x in rows if (x['pp_um'], x['centre_um'], x['frequency_hz'],
                                             x['model']) == (pp, c, f, m))
                per.append(f"{r['first_sight_erms_pct']:.4f}" if 'first_sight_erms_pct' in r
                           else f"left out ({r['skipped']})")
            cells.append(' / '.join(per))
        lines.append(f'| {pp:g} | {c:g} | ' + ' | '.join(cells) + ' |')
    return lines


def figure(out: str, rows: list[dict[str, Any]]) -> None:
    """The worst first sight over the three centres of each scan size, against its peak to
    peak, one panel per frequency: the paper's model dashed, the generalised one solid
    (lockstep circles, the wall-clock loop squares), the target dotted."""
    import matplotlib
    import matplotlib.ticker
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    freqs = sorted({r['frequency_hz'] for r in rows})
    fig, axs = plt.subplots(1, len(freqs), figsize=(4 * len(freqs), 3.6), squeeze=False)
    for ax, f in zip(axs[0], freqs):
        for (model, mode), style in zip(
                [(m, d) for d in ('lockstep', 'wall_clock') for m in MODELS],
                ('o--', 'o-', 's--', 's-')):
            done = [r for r in rows if r['frequency_hz'] == f and r['model'] == model
                    and r['mode'] == mode and 'first_sight_erms_pct' in r]
            pps = sorted({r['pp_um'] for r in done})
            worst = [max(r['first_sight_erms_pct'] for r in done if r['pp_um'] == pp)
                     for pp in pps]
            if pps:
                ax.plot(pps, worst, style, label=f'{model}, {mode}',
                        alpha=1.0 if mode == 'lockstep' else 0.6)
        ax.axhline(TARGET_PCT[f'{f:g}'], color='k', ls=':', lw=0.8, label='target')
        ax.set_xscale('log')
        ax.set_xticks(PP_UM, [f'{p:g}' for p in PP_UM])
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel('peak to peak [um]')
        ax.set_ylabel('worst first-sight e_rms [% of span]')
        ax.set_title(f'{f:g} Hz')
        ax.grid(True, which='both', alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle('Scans anywhere: the best first-sight loop, low / mid / high in the stroke '
                 '(20 kHz lockstep; the wall-clock loop at 10 kHz)')
    fig.tight_layout()
    os.makedirs(os.path.join(out, 'figures'), exist_ok=True)
    fig.savefig(os.path.join(out, 'figures', 'scans_anywhere.png'), dpi=110)
    plt.close(fig)


def run(out: str, quick: bool = False) -> dict[str, Any]:
    """Identify, then every scan of the grid; the report section (and its figure)."""
    t0 = time.monotonic()
    plant = PlantParams(rate_hz=RATE_HZ)
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as folder:
        paper_values, design = identify_axis(plant, folder, 'best')
    fit, hysteresis = identify_hysteresis_offline(plant, 'generalised')
    by_model = {'modified_pi': paper_values,
                'generalised': {**paper_values, **hysteresis_values(fit.params)}}
    print(f"[anywhere {time.monotonic() - t0:5.1f} s] identified: "
          f"{design['discrete']['best']['structure']}; input map {hysteresis['input_map']}, "
          f"held-out minor loops {hysteresis['minor_loop_validation_pct']}", flush=True)
    for model in MODELS:
        values = by_model[model]
        for pp, c, f in scan_grid(quick):
            rows.append(first_sight(values, plant, pp, c, f, model))
        done = [r['first_sight_erms_pct'] for r in rows
                if r['model'] == model and 'first_sight_erms_pct' in r]
        print(f'[anywhere {time.monotonic() - t0:5.1f} s] {model}: {len(done)} scans, worst '
              f'{max(done):.4f} %', flush=True)
    if not quick:
        wall_rows, timing = wall_clock_rows(quick, lambda t: print(
            f'[anywhere {time.monotonic() - t0:5.1f} s] {t}', flush=True))
        rows += wall_rows
    section = {'rows': rows, 'worst_pct': worst_pct(rows),
               'worst_pct_by_model': {m: worst_pct(rows, m) for m in MODELS},
               'input_map': hysteresis['input_map'],
               'minor_loop_validation_pct': hysteresis['minor_loop_validation_pct'],
               'sigma_h_pct': hysteresis['sigma_h_pct'], 'rate_hz': RATE_HZ,
               'run_through': 'offline, lockstep order (piezo_sim.offline)',
               'feedback': design['discrete']['best']['structure'],
               'wall_s': time.monotonic() - t0}
    if not quick:
        section['wall_clock_over_lockstep_max'] = {
            m: wall_clock_over_lockstep(rows, m) for m in MODELS}
        section['wall_clock_over_same_rate_max'] = {
            m: wall_clock_over_same_rate(rows, m) for m in MODELS}
        section['wall_clock'] = {'rate_hz': WALL_CLOCK_RATE_HZ, 'timing': timing,
                                 'run_through': 'the wall-clock fast loop in a thread '
                                 '(stage_wall_clock, one axis) against the simulated stage'}
    figure(out, rows)
    return section


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--out', default='results')
    ap.add_argument('--quick', action='store_true', help='two scan sizes at 100 Hz (tests)')
    a = ap.parse_args(argv)
    os.makedirs(a.out, exist_ok=True)
    section = run(a.out, a.quick)
    with open(os.path.join(a.out, 'scans_anywhere.json'), 'w') as f:
        json.dump(section, f, indent=2)


if __name__ == '__main__':
    main()
