"""Every value in the shipped parameter files says what it is, in one line.

A user edits these files first; a value without a word (its meaning, its unit) sends them
to the code. The rule: a parameter line carries a trailing ``# ...`` comment, or the
comment line right above it speaks for it (a value too long to share its line).
"""
import pathlib
import re

import pytest

CONFIG = pathlib.Path(__file__).resolve().parents[1] / 'src' / 'piezo_bringup' / 'config'
PARAM_LINE = re.compile(r'^\s{4,}[A-Za-z_][\w.]*:\s*\S')       # "    name: value"


def _uncommented(path):
    lines = path.read_text().splitlines()
    bad = []
    for i, line in enumerate(lines):
        if not PARAM_LINE.match(line) or '#' in line:
            continue
        above = lines[i - 1].strip() if i else ''
        if not above.startswith('#'):
            bad.append(f'{path.name}:{i + 1}: {line.strip()}')
    return bad


@pytest.mark.parametrize('name', sorted(p.name for p in CONFIG.glob('*.yaml')))
def test_every_value_says_what_it_is(name):
    bad = _uncommented(CONFIG / name)
    assert not bad, 'values without a comment:\n' + '\n'.join(bad)
