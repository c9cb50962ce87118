"""tools/analysis/compare_metrics.py: a metric file that cannot be read is named (the table itself
is tested in tests/tools/test_compare_metrics.py)."""

from __future__ import annotations

import importlib.util
import json
import math
import os.path as osp

import pytest

from ..conftest import REPO_ROOT


@pytest.fixture(scope='module')
def tool():
    path = osp.join(REPO_ROOT, 'tools', 'analysis', 'compare_metrics.py')
    spec = importlib.util.spec_from_file_location('compare_metrics', path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_metric_files_load_with_null_as_nan(tool, tmp_path):
    path = tmp_path / 'a.json'
    path.write_text(json.dumps({'occ4d/STQ': 12.5, 'occ4d/AQ': None}))
    loaded = tool.load_metrics(str(path))
    assert loaded['occ4d/STQ'] == 12.5 and math.isnan(loaded['occ4d/AQ'])
    assert tool.metric_table({'a': loaded}, keys=('STQ', 'AQ')).splitlines()[2].split() == ['AQ', 'nan']


@pytest.mark.parametrize(
    'content, match',
    [(None, 'cannot be read as JSON'), ('{"STQ": 1', 'cannot be read as JSON'), ('[1, 2]', 'holds a list')],
)
def test_an_unreadable_metric_file_is_named(tool, tmp_path, capsys, content, match):
    path = tmp_path / 'metrics.json'
    if content is not None:
        path.write_text(content)
    with pytest.raises(ValueError, match=match) as info:
        tool.load_metrics(str(path))
    assert str(path) in str(info.value)
    with pytest.raises(SystemExit) as exit_info:
        tool.main([f'LaGS={path}'])
    assert exit_info.value.code == 2 and f'metric file {path}' in capsys.readouterr().err
