"""Every section a file of the project cites by name exists where it says.

Code, configs and docs point readers at sections (``docs/guide.md "Topics and QoS"``,
``README "Two commands"``); a section renamed or moved leaves such a pointer dangling, as
eight did once. A cited section matches a heading of that file when the heading starts with
the cited words."""

import os
import re

import pytest

from conftest import ROOT

CITATION = re.compile(r'(README|docs/[a-z_]+\.md),? ["“]([^"”\n]+)["”]')
SEARCHED = ('src', 'tests', 'benchmarks', 'tools', 'docs', 'Makefile', 'README.md')
SUFFIXES = ('.py', '.yaml', '.xml', '.msg', '.srv', '.md', '.bash', '.sh', 'Makefile')


def _files():
    for top in SEARCHED:
        path = os.path.join(ROOT, top)
        if os.path.isfile(path):
            yield path
            continue
        for d, dirs, files in os.walk(path):
            dirs[:] = [x for x in dirs if x not in ('__pycache__', 'build', 'install')]
            for f in files:
                if f.endswith(SUFFIXES):
                    yield os.path.join(d, f)


def _headings(doc):
    target = os.path.join(ROOT, 'README.md' if doc == 'README' else doc)
    with open(target) as f:
        return [line.lstrip('#').strip() for line in f if line.startswith('#')]


def citations():
    found = []
    for path in _files():
        if path.endswith('test_doc_citations.py'):
            continue
        with open(path, errors='replace') as f:
            text = f.read()
        for m in CITATION.finditer(text):
            found.append((os.path.relpath(path, ROOT), m.group(1), m.group(2)))
    return found


def test_the_project_cites_sections():
    assert len(citations()) >= 5


@pytest.mark.parametrize('where, doc, section', citations())
def test_every_cited_section_exists(where, doc, section):
    headings = _headings(doc)
    assert any(h.startswith(section) for h in headings), \
        f'{where} cites {doc} "{section}"; its sections: {headings}'
