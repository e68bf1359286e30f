"""The README's figures, written from a ``make demo`` report instead of typed by hand.

``make demo`` ends by writing ``results/readme_figures.md`` with this block; ``make readme``
puts it into README.md between the two marker lines (:data:`BEGIN`, :data:`END`), so every
figure the README quotes is one a run printed. Only what the report holds is written: a
section the run left out (``--no-wall-clock``, ``--no-stage``) is left out here too.

    python -m piezo_bringup.readme_figures results/report.json --readme README.md
"""

import argparse
import datetime
import json
import sys
from collections.abc import Mapping
from typing import Any

from .experiments import Results

BEGIN = '<!-- figures: written by `make readme` from results/report.json; do not edit -->'
END = '<!-- end of the figures of make demo -->'
PAPER_WITH_VC = {'1': '0.0071', '10': '0.040', '50': '0.32', '100': '0.93'}   # Table 2


def _p(x: object) -> str:
    """A percentage to 3 significant figures, '-' where the run has none."""
    return f'{x:.3g}' if isinstance(x, (int, float)) else '-'


def _row(label: str, cells: list[str]) -> str:
    return f"| {label} | {' | '.join(cells)} |"


def table2_lines(R: Mapping[str, Any]) -> list[str]:
    """First sight and learned on the 60 um sine, lockstep and wall clock, beside Table 2."""
    res = Results.from_json(R)
    freqs = list(res.sine)
    lines = [_row('60 µm sine, e_rms [%]', [f'{f} Hz' for f in freqs]),
             '|---' * (len(freqs) + 1) + '|',
             _row('paper, with vibration compensation', [PAPER_WITH_VC.get(f, '-')
                                                         for f in freqs]),
             _row(f"first sight, lockstep {R['sample_rate_hz'] / 1e3:g} kHz",
                  [_p(res.sine[f].best_first_sight_erms_pct) for f in freqs]),
             _row('learned, lockstep', [_p(res.sine[f].learned_erms_pct) for f in freqs]),
             _row("learning's worst period, lockstep",
                  [_p(res.learning[f'sine_{f}hz_learned'].worst_period_erms_pct)
                   for f in freqs])]
    w = R.get('wall_clock', {})
    if w.get('sine'):
        rate = f"{w['rate_hz'] / 1e3:g} kHz" if 'rate_hz' in w else ''
        lines += [_row(f'first sight, wall-clock fast loop {rate}'.rstrip(),
                       [_p(w['sine'].get(f, {}).get('best_first_sight_erms_pct'))
                        for f in freqs]),
                  _row('learned, wall-clock fast loop',
                       [_p(w['sine'].get(f, {}).get('learned_erms_pct')) for f in freqs])]
    sa = R.get('scans_anywhere', {}).get('worst_pct_by_model', {})
    for model, label in (('modified_pi', "paper's model"), ('generalised', 'generalised model')):
        worst = sa.get(model, {}).get('lockstep')
        if worst:
            lines.append(_row(f'5–60 µm scans anywhere, worst first sight, lockstep, {label}',
                              [_p(worst.get(f)) for f in freqs]))
    return lines


def raster_lines(R: Mapping[str, Any]) -> list[str]:
    """The two-axis raster per line rate and mode: fast and slow axis, coupling."""
    if 'raster' not in R:
        return []
    lines = ['', '| 30 × 30 µm raster, 100 lines, e_rms [%] of span | first sight, fast axis '
             '| learned, fast axis | learned, slow axis | slow axis from coupling, without → '
             'with decoupling |', '|---|---|---|---|---|']
    for rate, modes in R['raster'].items():
        for mode, r in modes.items():
            fast, slow = r['fast'], r['slow']
            c = slow.get('coupling_erms_pct', {})
            lines.append(_row(f"{rate} Hz lines, {mode.replace('_', ' ')}",
                              [_p(fast.get('first_sight_erms_pct')),
                               _p(fast.get('learned_erms_pct')),
                               _p(slow.get('learned_erms_pct')),
                               f"{_p(c.get('without_decoupling'))} → "
                               f"{_p(c.get('with_decoupling'))}"]))
    return lines


def block(R: Mapping[str, Any], date: str) -> str:
    """The README's figures block, marker lines included."""
    ih = R['identification']['hysteresis']
    best = R['design']['best']
    head = (f"From `results/report.json` of `make demo` ({date}). The identified inverse P–I "
            f"fits to σ_h {_p(ih['sigma_h_pct'])} % with {ih['tracking_operators']} operators "
            f"(paper 0.55 %); the best feedback is {best['structure']} at GM "
            f"{best['gain_margin_db']:.1f} dB, tracking bandwidth "
            f"{best['tracking_bandwidth_hz']:.0f} Hz.")
    return '\n'.join([BEGIN, head, '', *table2_lines(R), *raster_lines(R), END])


def replace_block(readme: str, new_block: str) -> str:
    """``readme`` with the text from :data:`BEGIN` to :data:`END` replaced by ``new_block``."""
    start, end = readme.find(BEGIN), readme.find(END)
    if start < 0 or end < start:
        raise ValueError('the README has no figures block (its two marker lines are missing)')
    return readme[:start] + new_block + readme[end + len(END):]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('report', help='results/report.json of make demo')
    ap.add_argument('--readme', help='rewrite the figures block of this README')
    ap.add_argument('--out', help='write the block to this file')
    ap.add_argument('--date', default=datetime.date.today().isoformat())
    a = ap.parse_args(argv)
    try:
        with open(a.report) as f:
            text = block(json.load(f), a.date)
        if a.readme:
            with open(a.readme) as f:
                new = replace_block(f.read(), text)
            with open(a.readme, 'w') as f:
                f.write(new)
            print(f'{a.readme}: figures block written from {a.report}')
    except (OSError, ValueError, KeyError) as exc:
        print(f'readme_figures: {exc!r}', file=sys.stderr)
        return 2
    if a.out:
        with open(a.out, 'w') as f:
            f.write(text + '\n')
    if not (a.readme or a.out):
        print(text)
    return 0


if __name__ == '__main__':
    sys.exit(main())
