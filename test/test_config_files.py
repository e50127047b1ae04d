"""config/estimator.yaml and docs/parameters.md agree with the parameter table."""

from __future__ import annotations

import re
from pathlib import Path

from wiener_mapping.io.params_file import read_blocks
from wiener_mapping.params import PARAMETERS, markdown

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config' / 'estimator.yaml'

#: Keys config/estimator.yaml sets to other than the built-in default, with the value: the
#: simulator's frames. Their comment must give the built-in default.
CONFIG_DEPLOYMENT_VALUES = {'velocity_frame': 'map', 'depth_frame': 'sonar'}


def test_docs_parameters_md_is_generated_from_the_table() -> None:
    doc = (ROOT / 'docs' / 'parameters.md').read_text()
    assert doc == markdown(), ('docs/parameters.md is out of date: run '
                               'python -m wiener_mapping.params > docs/parameters.md')
    for name in PARAMETERS:
        assert f'| `{name}` |' in doc


def test_config_file_holds_exactly_the_table_with_its_defaults() -> None:
    (params,) = read_blocks(CONFIG).values()
    assert list(params) != [] and set(params) == set(PARAMETERS)
    for name, spec in PARAMETERS.items():
        value = spec.check(name, params[name])       # also: the file's types are right
        expected = CONFIG_DEPLOYMENT_VALUES.get(name, spec.default)
        assert value == expected, f'config/estimator.yaml: {name} is {value!r}, table {expected!r}'


def test_config_file_has_a_comment_with_the_unit_above_every_key() -> None:
    lines = CONFIG.read_text().splitlines()
    key = re.compile(r'^    (\w+):')
    for i, line in enumerate(lines):
        m = key.match(line)
        if not m:
            continue
        name = m.group(1)
        comment = []
        j = i - 1
        while j >= 0 and lines[j].lstrip().startswith('#') and not lines[j].lstrip().startswith(
                '# ----'):
            comment.insert(0, lines[j].strip().lstrip('#').strip())
            j -= 1
        text = ' '.join(comment)
        assert comment, f'config/estimator.yaml: no comment above {name}'
        unit = PARAMETERS[name].unit
        if unit:
            assert f'[{unit}' in text, f'config/estimator.yaml: the comment of {name} lacks [{unit}]'
        if name in CONFIG_DEPLOYMENT_VALUES:
            assert 'Built-in default' in text, name
