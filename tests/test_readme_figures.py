"""README.md's figures are a block written by ``make readme`` from a ``make demo`` report,
not typed by hand: the block in the README has the generator's shape line for line (its
numbers aside), and rewriting it changes nothing else in the file."""

import json
import os
import re

import pytest

from piezo_bringup import readme_figures
from piezo_bringup.experiments import (
    TRACKING,
    HysteresisResult,
    LearningResult,
    Results,
    StepResult,
    TrajectoryResult,
)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NUMBER = re.compile(r'\d+(\.\d+)?(e-?\d+)?')


def _trajectory(scale: float) -> TrajectoryResult:
    return TrajectoryResult.of_runs({g: scale * (i + 1) for i, g in
                                     enumerate((*TRACKING, 'learned'))}, 20)


def _report() -> dict:
    """A report with every section the block reads (the numbers are arbitrary)."""
    sine = {f: _trajectory(0.001 * int(f)) for f in ('1', '10', '50', '100')}
    learning = {f'sine_{f}hz_learned': LearningResult.beside([0.3, 0.2, 0.1], 0.4)
                for f in sine}
    learning['fig15_triangle_learned'] = LearningResult.beside([0.3, 0.2], 0.4)
    res = Results(HysteresisResult(13.0, 2.0, 0.07, 0.007, 75.0, 74.0),
                  StepResult(0.5, 1.5, 0.01), sine, _trajectory(0.01), learning)
    axis = {'first_sight_erms_pct': 0.1, 'learned_erms_pct': 0.01}
    slow = dict(axis, coupling_erms_pct={'without_decoupling': 0.1, 'with_decoupling': 0.01})
    return {**res.as_json(), 'sample_rate_hz': 20000.0,
            'identification': {'hysteresis': {'sigma_h_pct': 0.79, 'tracking_operators': 10}},
            'design': {'best': {'structure': 'PI + lead + lag', 'gain_margin_db': 6.0,
                                'tracking_bandwidth_hz': 205.0}},
            'wall_clock': {'rate_hz': 10000.0, 'sine': {f: {'best_first_sight_erms_pct': 0.1,
                                                            'learned_erms_pct': 0.01}
                                                        for f in sine}},
            'scans_anywhere': {'worst_pct_by_model': {
                m: {'lockstep': {'10': 0.08, '50': 0.4, '100': 0.8}}
                for m in ('modified_pi', 'generalised')}},
            'raster': {r: {m: {'fast': axis, 'slow': slow} for m in ('lockstep', 'wall_clock')}
                       for r in ('50', '100')}}


def _readme() -> str:
    with open(os.path.join(ROOT, 'README.md'), encoding='utf-8') as f:
        return f.read()


def _shape(text: str) -> list[str]:
    """The lines with every number (and the date in parentheses) masked."""
    text = re.sub(r'`make demo` \([^)]*\)', '`make demo` (DATE)', text)
    return [NUMBER.sub('#', line) for line in text.splitlines()]


def test_the_readme_block_is_the_generators_output():
    readme = _readme()
    i, j = readme.index(readme_figures.BEGIN), readme.index(readme_figures.END)
    in_readme = readme[i:j + len(readme_figures.END)]
    assert _shape(in_readme) == _shape(readme_figures.block(_report(), 'today'))


def test_rewriting_the_block_changes_only_the_block():
    readme = _readme()
    new = readme_figures.replace_block(readme, readme_figures.block(_report(), 'today'))
    i = readme.index(readme_figures.BEGIN)
    assert new[:i] == readme[:i]
    tail = readme[readme.index(readme_figures.END):]
    assert new.endswith(tail)
    assert readme_figures.replace_block(new, readme_figures.block(_report(), 'today')) == new


def test_a_report_without_the_optional_sections_leaves_their_rows_out():
    r = _report()
    for k in ('wall_clock', 'scans_anywhere', 'raster'):
        del r[k]
    text = readme_figures.block(r, 'today')
    assert 'wall-clock' not in text and 'raster' not in text and 'anywhere' not in text
    assert '| first sight, lockstep 20 kHz | 0.001 | 0.01 | 0.05 | 0.1 |' in text


def test_errors_are_clear(tmp_path):
    with pytest.raises(ValueError, match='marker'):
        readme_figures.replace_block('# no block here\n', 'x')
    bad = tmp_path / 'README.md'
    bad.write_text('# no block\n')
    report = tmp_path / 'report.json'
    report.write_text(json.dumps(_report()))
    assert readme_figures.main([str(report), '--readme', str(bad)]) == 2
    assert bad.read_text() == '# no block\n'
    assert readme_figures.main([str(tmp_path / 'missing.json')]) == 2
