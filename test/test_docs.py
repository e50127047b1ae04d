"""The repository is self-contained: its docs hold the equations and facts the code cites."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: Names of documents that live outside this repository and must never be cited (spelled
#: with character classes so that this file does not cite them itself, and needs no exemption).
OUTSIDE = re.compile(r'SPE[C] §|SPE[C]\.md|FIELD[-]NOTES|ROS[-]ON[-]PYPI|\.\./share[d]')


def _tracked(*suffixes: str) -> list[Path]:
    out = subprocess.run(['git', 'ls-files', '--cached', '--others', '--exclude-standard'],
                         cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    return [ROOT / f for f in out if f.endswith(suffixes) and (ROOT / f).is_file()]


def test_nothing_cites_a_document_outside_the_repository() -> None:
    hits = [f'{p.relative_to(ROOT)}:{i}: {line.strip()}'
            for p in _tracked('.py', '.md', '.yaml', '.cfg', '.xml', '.txt')
            for i, line in enumerate(p.read_text(errors='replace').splitlines(), 1)
            if OUTSIDE.search(line)]
    assert not hits, 'references to documents outside the repository:\n' + '\n'.join(hits)


def test_every_cited_section_of_the_docs_exists() -> None:
    """``docs/<page>.md §N`` citations point at a ``## N.`` heading of that page."""
    cite = re.compile(r'(?:docs/)?(\w+)\.md §(\d+)')
    missing = []
    for p in _tracked('.py', '.md', '.yaml'):
        for page, sec in cite.findall(p.read_text(errors='replace')):
            doc = ROOT / 'docs' / f'{page}.md'
            if not doc.is_file():
                if (ROOT / 'docs').joinpath(f'{page}.md').exists() or page in ('README',):
                    continue
                missing.append(f'{p.relative_to(ROOT)}: {page}.md does not exist')
                continue
            if not re.search(rf'^## {sec}\. ', doc.read_text(), flags=re.M):
                missing.append(f'{p.relative_to(ROOT)}: {page}.md has no section {sec}')
    assert not missing, '\n'.join(sorted(set(missing)))
