"""The main job's "scans anywhere" part: first-sight sines of 5 to 60 um peak to peak,
centred low, mid and high in the stroke, at 10, 50 and 100 Hz (offline, lockstep).

Why: Table 2 is one scan, a 60 um sine around mid-stroke; users scan what their sample
needs, a few micrometres anywhere in the stroke. Each scan here is judged as Table 2 judges
its sines (e_rms, eq. 12, in % of the scan's own span, over the run from 20 % of its
duration on), on the best first-sight loop (2-DOF inverse, best feedback) identified and
designed as ``identify_stage --feedback best`` does (``offline_identification``). Each run
starts with the stage held at the scan's centre, where a sine starts.

Offline, in the graph's lockstep order (``piezo_sim.offline``: the graph equals it to 1e-9
for one axis, ``tests/test_graph_lockstep.py``), at the main job's 20 kHz. The hysteresis
model is the paper's modified P-I, the only one the project has; a scan the stroke or the
identified range cannot hold is left out with the reason (``skipped``).

    python -m piezo_bringup.scans_anywhere --out results [--quick]
"""

import argparse
import json
import os
import tempfile
import time
from collections.abc import Iterator

from piezo_compensation.core import metrics
from piezo_compensation.core.control_loop import TrajectorySpec
from piezo_compensation.core.parameters import identified_range_m, outside_identified_range
from piezo_sim.plant import PlantParams

from .experiments import sine_duration_s
from .offline_identification import identify_axis, offline_stage

RATE_HZ = 20000.0
PP_UM = (5.0, 10.0, 30.0, 60.0)
FREQUENCIES_HZ = (10.0, 50.0, 100.0)
STROKE_USED_UM = (5.0, 70.0)        # scans are centred so that they stay inside this
HOLD_S = 0.05                       # at the scan's centre before it starts
MODEL = 'modified_pi'               # the paper's model (eq. 2)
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


def first_sight(values: dict, plant: PlantParams, pp_um: float, centre_um: float,
                f_hz: float) -> dict:
    """One scan at first sight: its row of the table (or why it was skipped)."""
    st = offline_stage(values, plant)
    amp, centre = 0.5 * pp_um * 1e-6, centre_um * 1e-6
    row = {'pp_um': pp_um, 'centre_um': centre_um, 'frequency_hz': f_hz, 'model': MODEL,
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
    c = st.loop.counters
    if rec.fault.any():
        return {**row, 'skipped': f'fault: {st.loop.fault_reason}'}
    if c.saturated_samples + c.slew_limited_samples > limited0:
        return {**row, 'skipped': 'the voltage or slew limit was hit (the stroke cannot '
                                  'follow it)'}
    k0 = int(0.2 * len(rec.measured_m))
    return {**row, 'first_sight_erms_pct': metrics.e_rms_pct(rec.measured_m[k0:],
                                                             rec.reference_m[k0:])}


def worst_pct(rows: list[dict]) -> dict:
    """``worst_pct.<mode>.<frequency_hz>``: the worst first sight of each frequency."""
    out: dict = {}
    for r in rows:
        if 'first_sight_erms_pct' not in r:
            continue
        f = f"{r['frequency_hz']:g}"
        by_f = out.setdefault(r['mode'], {})
        by_f[f] = max(by_f.get(f, 0.0), r['first_sight_erms_pct'])
    return out


TARGET_PCT = {'10': 0.04, '50': 0.25, '100': 0.5}     # every scan at first sight


def summary_lines(section: dict) -> list[str]:
    """The printed summary's lines: the worst scan of each frequency against its target."""
    if 'rows' not in section:
        return [f"scans anywhere: NOT COMPLETE: {section.get('error', 'no rows')}"]
    done = [r for r in section['rows'] if 'first_sight_erms_pct' in r]
    skipped = len(section['rows']) - len(done)
    out = []
    for mode, by_f in section['worst_pct'].items():
        cells = []
        for f, worst in by_f.items():
            mark = 'met' if worst <= TARGET_PCT[f] else 'missed'
            cells.append(f'{f} Hz {worst:.3g} % (target {TARGET_PCT[f]:g}, {mark})')
        out.append(f'scans anywhere ({mode}, {len(done)} scans 5-60 um p-p, worst first '
                   f'sight): ' + ', '.join(cells)
                   + (f'; {skipped} left out' if skipped else ''))
    return out


def md_lines(section: dict) -> list[str]:
    """report.md's table: one row per scan size and centre, one column per frequency."""
    if 'rows' not in section:
        return []
    freqs = sorted({r['frequency_hz'] for r in section['rows']})
    lines = ['', '## Scans anywhere (first sight, the modified P-I model, '
             f"{section['rate_hz']:g} Hz lockstep)", '',
             "e_rms in % of each scan's own span, the best first-sight loop "
             f"({section['feedback']}); figure `figures/scans_anywhere.png`.", '',
             '| p-p [um] | centre [um] | ' + ' | '.join(f'{f:g} Hz' for f in freqs) + ' |',
             '|---|---|' + '---|' * len(freqs)]
    keys = sorted({(r['pp_um'], r['centre_um']) for r in section['rows']})
    for pp, c in keys:
        cells = []
        for f in freqs:
            r = next(x for x in section['rows'] if (x['pp_um'], x['centre_um'],
                                                     x['frequency_hz']) == (pp, c, f))
            cells.append(f"{r['first_sight_erms_pct']:.4f}" if 'first_sight_erms_pct' in r
                         else f"left out: {r['skipped']}")
        lines.append(f'| {pp:g} | {c:g} | ' + ' | '.join(cells) + ' |')
    lines.append('')
    lines.append('Targets (every scan): ' + ', '.join(f'{f} Hz <= {t:g} %'
                                                      for f, t in TARGET_PCT.items())
                 + '. ' + ' '.join(summary_lines(section)))
    return lines


def figure(out: str, rows: list[dict]) -> None:
    """e_rms % of each scan against its peak to peak, one panel per frequency, one line per
    centre (low / mid / high), the 60 um mid-stroke scan of Table 2 at the right."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    freqs = sorted({r['frequency_hz'] for r in rows})
    fig, axs = plt.subplots(1, len(freqs), figsize=(4 * len(freqs), 3.6), squeeze=False)
    for ax, f in zip(axs[0], freqs):
        done = [r for r in rows if r['frequency_hz'] == f and 'first_sight_erms_pct' in r]
        for place, pick in (('low', min), ('mid', None), ('high', max)):
            pts = []
            for pp in sorted({r['pp_um'] for r in done}):
                at = [r for r in done if r['pp_um'] == pp]
                r = next((x for x in at if x['centre_um'] == 37.5), None) if pick is None \
                    else pick(at, key=lambda x: x['centre_um'])
                if r is not None and (pick is None or r['centre_um'] != 37.5):
                    pts.append((pp, r['first_sight_erms_pct']))
            if pts:
                ax.plot(*zip(*pts), 'o-', label=f'centred {place}')
        ax.set_xscale('log')
        ax.set_xlabel('peak to peak [um]')
        ax.set_ylabel('first-sight e_rms [% of the span]')
        ax.set_title(f'{f:g} Hz')
        ax.grid(True, which='both', alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle('Scans anywhere: the best first-sight loop, the modified P-I model '
                 '(20 kHz, lockstep)')
    fig.tight_layout()
    os.makedirs(os.path.join(out, 'figures'), exist_ok=True)
    fig.savefig(os.path.join(out, 'figures', 'scans_anywhere.png'), dpi=110)
    plt.close(fig)


def run(out: str, quick: bool = False) -> dict:
    """Identify, then every scan of the grid; the report section (and its figure)."""
    t0 = time.monotonic()
    plant = PlantParams(rate_hz=RATE_HZ)
    with tempfile.TemporaryDirectory() as folder:
        values, design = identify_axis(plant, folder, 'best')
    print(f"[anywhere {time.monotonic() - t0:5.1f} s] identified: sigma_h "
          f"{design['sigma_h_pct']:.3f} %, {design['discrete']['best']['structure']}",
          flush=True)
    rows = []
    for pp, c, f in scan_grid(quick):
        rows.append(first_sight(values, plant, pp, c, f))
        r = rows[-1]
        print(f'[anywhere {time.monotonic() - t0:5.1f} s] {pp:g} um p-p at {c:g} um, {f:g} Hz:'
              + (f" {r['first_sight_erms_pct']:.4f} %" if 'skipped' not in r
                 else f" skipped ({r['skipped']})"), flush=True)
    section = {'rows': rows, 'worst_pct': worst_pct(rows), 'rate_hz': RATE_HZ,
               'run_through': 'offline, lockstep order (piezo_sim.offline)',
               'feedback': design['discrete']['best']['structure'],
               'wall_s': time.monotonic() - t0}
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
