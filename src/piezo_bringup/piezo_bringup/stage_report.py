"""The two-axis part of ``results/report.md`` and of the printed summary (``stage_scans``'s
figures, as the main job merged them into the report: ``raster``, ``lissajous``,
``coupling``, ``stage``)."""

from collections.abc import Mapping
from typing import Any

# the targets for the raster of 30 um, 20 kHz lockstep, first sight (fast axis over
# the whole line), the slow axis' error from coupling with decoupling, learned
TARGETS = {'50': {'fast': 0.3}, '100': {'fast': 0.5}}
COUPLING_TARGET_PCT = 0.05
LEARNED_TARGET_PCT = 0.02
LABELS = {'open_loop': 'open loop (linear map)', 'paper': "the paper's chain (PI + notch)",
          'best_without_decoupling': 'best first sight, no decoupling',
          'best': 'best first sight, static decoupling',
          'best_dynamic_decoupling': 'best first sight, dynamic decoupling',
          'learned': 'learned (both axes per line pair; lines from line pair 1: line pair 0 '
                     'fades in from the held point)'}


def _f(x: object, digits: int = 4) -> str:
    return f'{x:.{digits}f}' if isinstance(x, (int, float)) else '-'


def _mark(value: float, bound: float) -> str:
    return 'met' if value <= bound else 'missed'


def stage_md(R: Mapping[str, Any]) -> list[str]:
    """Markdown lines of the two-axis section ([] if the report has none)."""
    if 'raster' not in R:
        return []
    st = R.get('stage', {})
    c = R['coupling']
    axes = c['axes']
    model = {'generalised': 'the generalised direct inverse (play operators on an input map '
                            'chosen by held-out minor loops; docs/design.md)',
             'modified_pi': "the paper's modified P-I (eq. 2)"}.get(
        st.get('hysteresis_model', ''), st.get('hysteresis_model', '?'))
    lines = ['', '## A two-axis stage: rasters, a Lissajous scan, coupling', '',
             f"{st.get('run_through', '')}. Each axis' inverse hysteresis: {model}.", '',
             '### Coupling: the static matrix (rows: the axis that sees the motion)', '',
             '| | ' + ' | '.join(f'from {a}' for a in axes) + ' |',
             '|---' * (len(axes) + 1) + '|']
    for i, a in enumerate(axes):
        lines.append(f'| {a}, identified | ' + ' | '.join(
            f'{x * 100:.3f} %' for x in c['identified'][i]) + ' |')
        lines.append(f'| {a}, simulated | ' + ' | '.join(
            f'{x * 100:.3f} %' for x in c['simulated'][i]) + ' |')
    for f, modes in R['raster'].items():
        s = modes['lockstep']
        sc = s['scan']
        lines += ['', f"### Raster {sc['span_um']:g} x {sc['span_um']:g} um, {sc['lines']} lines, "
                  f"fast axis {sc['fast_axis']} at {f} Hz ({sc['fast_shape']}, "
                  f"{sc['linear_fraction'] * 100:g} % linear), lockstep", '',
                  "e_rms in % of each axis' span; the slow axis' error from coupling is its "
                  'motion minus that of the same run on the stage without coupling.', '',
                  '| configuration | fast, whole line | fast, linear part | slow, whole line '
                  '| slow, from coupling | wrong pixels |', '|---|---|---|---|---|---|']
        wrong = s['images']['wrong_pixels_pct']
        for label, row in s['configs'].items():
            lines.append(f"| {LABELS.get(label, label)} | {_f(row['fast']['erms_pct'])} | "
                         f"{_f(row['fast']['linear_erms_pct'])} | {_f(row['slow']['erms_pct'])} "
                         f"| {_f(row['slow']['coupling_erms_pct'])} | "
                         f"{_f(wrong.get(label), 1) if label in wrong else '-'} |")
        lines += ['', _targets_line(f, s)]
    lj = R['lissajous']['lockstep']
    sc = lj['scan']
    lines += ['', f"### Lissajous {sc['frequencies_hz'][0]:g} / {sc['frequencies_hz'][1]:g} Hz, "
              f"{sc['span_um']:g} um, {sc['periods']} periods", '',
              '| axis | mode | first sight | learning, worst period (from period 1) | '
              'learned, last period |', '|---|---|---|---|---|']
    for mode, lm in R['lissajous'].items():
        for a in sc['axes']:
            per = lm[a].get('learned_erms_pct_per_period') or []
            lines.append(f"| {a} | {mode} | {_f(lm[a]['first_sight_erms_pct'])} | "
                         f"{_f(max(per[1:]) if len(per) > 1 else None)} | "
                         f"{_f(lm[a]['learned_erms_pct'])} |")
    return lines + wall_clock_md(R)


def wall_clock_md(R: Mapping[str, Any]) -> list[str]:
    """The raster on the wall-clock fast loop beside lockstep, and the loop's timing."""
    wc = R.get('stage', {}).get('wall_clock')
    if not wc:
        return []
    lines = ['', '### The raster on the wall-clock fast loop', '']
    if 'error' in wc:
        return lines + [f"Not complete: {wc['error']}."]
    t = wc['timing']
    lines += [f"{wc['run_through']}; {wc['rate_hz']:g} Hz (lockstep: "
              f"{R['stage'].get('rate_hz', 20000):g} Hz). During the runs the loop missed "
              f"{t['run_missed_pct']:.2f} % of its ticks (a missed tick delays the simulated "
              f"stage, it does not change its samples); tick {t['tick_cost_mean_us']:.1f} us "
              f"mean, {t['tick_cost_max_us']:.0f} us max; {t['exceptions']} exceptions.", '',
              '| line rate | axis | lockstep first sight | wall clock first sight | ratio | '
              'lockstep learned | wall clock learned | slow from coupling, wall clock, '
              'without -> with decoupling |', '|---|---|---|---|---|---|---|---|']
    for f, modes in R['raster'].items():
        if 'wall_clock' not in modes:
            continue
        ls, w = modes['lockstep'], modes['wall_clock']
        for role in ('fast', 'slow'):
            a, b = ls[role]['first_sight_erms_pct'], w[role]['first_sight_erms_pct']
            cpl = w['slow']['coupling_erms_pct']
            lines.append(f"| {f} Hz | {role} | {_f(a)} | {_f(b)} | {b / a:.2f} | "
                         f"{_f(ls[role]['learned_erms_pct'])} | "
                         f"{_f(w[role]['learned_erms_pct'])} | " +
                         (f"{_f(cpl['without_decoupling'])} -> {_f(cpl['with_decoupling'])}"
                          if role == 'slow' else '') + ' |')
    return lines


def _targets_line(f: str, s: Mapping[str, Any]) -> str:
    fast = s['fast']['first_sight_erms_pct']
    bound = TARGETS.get(f, {}).get('fast', float('nan'))
    with_, without = (s['slow']['coupling_erms_pct'][k]
                      for k in ('with_decoupling', 'without_decoupling'))
    learned = max(s['fast']['learned_erms_pct'], s['slow']['learned_erms_pct'])
    return (f'Targets: fast axis first sight {_f(fast)} % <= {bound:g} % '
            f'({_mark(fast, bound)}); slow axis from coupling {_f(with_)} % with decoupling '
            f'<= {COUPLING_TARGET_PCT:g} % ({_mark(with_, COUPLING_TARGET_PCT)}), '
            f'{without / max(with_, 1e-12):.1f} x smaller than without (>= 5 x); learned at '
            f"line pair {s['learned_line_pair']}: fast {_f(s['fast']['learned_erms_pct'])} %, "
            f"slow {_f(s['slow']['learned_erms_pct'])} % <= {LEARNED_TARGET_PCT:g} % "
            f'({_mark(learned, LEARNED_TARGET_PCT)}).')


def stage_summary(R: Mapping[str, Any]) -> list[str]:
    """The printed summary's lines for the two-axis part."""
    if 'raster' not in R:
        return []
    out = []
    c = R['coupling']
    out.append('coupling identified / simulated [%]: ' + ', '.join(
        f"{a}<-{b} {c['identified'][i][j] * 100:.3f} / {c['simulated'][i][j] * 100:.3f}"
        for i, a in enumerate(c['axes']) for j, b in enumerate(c['axes']) if i != j))
    for f, modes in R['raster'].items():
        s = modes['lockstep']
        cpl = s['slow']['coupling_erms_pct']
        out.append(f"raster {f} Hz (lockstep): fast {_f(s['fast']['first_sight_erms_pct'])} % "
                   f"(linear {_f(s['fast']['first_sight_linear_erms_pct'])} %), slow from "
                   f"coupling {_f(cpl['without_decoupling'])} -> {_f(cpl['with_decoupling'])} "
                   f"%, learned fast {_f(s['fast']['learned_erms_pct'])} / slow "
                   f"{_f(s['slow']['learned_erms_pct'])} %")
        w = modes.get('wall_clock')
        if w:
            out.append(f"raster {f} Hz (wall clock, "
                       f"{R['stage']['wall_clock']['rate_hz']:g} Hz): fast "
                       f"{_f(w['fast']['first_sight_erms_pct'])} %, slow from coupling "
                       f"{_f(w['slow']['coupling_erms_pct']['without_decoupling'])} -> "
                       f"{_f(w['slow']['coupling_erms_pct']['with_decoupling'])} %, learned "
                       f"fast {_f(w['fast']['learned_erms_pct'])} / slow "
                       f"{_f(w['slow']['learned_erms_pct'])} %")
    for mode, lj in R['lissajous'].items():
        out.append(f'Lissajous ({mode}): ' + ', '.join(
            f"{a} {_f(lj[a]['first_sight_erms_pct'])} -> {_f(lj[a]['learned_erms_pct'])} %"
            for a in R['lissajous']['lockstep']['scan']['axes']))
    wc = R.get('stage', {}).get('wall_clock', {})
    if 'timing' in wc:
        out.append(f"wall-clock stage loop: {wc['timing']['run_missed_pct']:.2f} % of its ticks "
                   f"missed during the runs, tick {wc['timing']['tick_cost_mean_us']:.1f} us")
    elif 'error' in wc:
        out.append(f"wall-clock stage loop: not complete: {wc['error']}")
    return out
