"""tools/analysis/compare_metrics.py: the side-by-side table of the demo."""

import importlib.util
import os.path as osp

from tests.conftest import REPO_ROOT


def _module():
    path = osp.join(REPO_ROOT, 'tools', 'analysis', 'compare_metrics.py')
    spec = importlib.util.spec_from_file_location('compare_metrics', path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_table_matches_prefixed_keys_and_marks_missing_ones():
    table = _module().metric_table(
        {'LaGS': {'occ4d/AQ': 3.146, 'occ4d/STQ': 10.0}, 'Per-Frame': {'AQ': 2.2}}, keys=('AQ', 'STQ')
    )
    lines = table.splitlines()
    assert lines[0].split() == ['metric', '(%)', 'LaGS', 'Per-Frame']
    assert lines[1].split() == ['AQ', '3.15', '2.20']
    assert lines[2].split() == ['STQ', '10.00', '-']


def test_several_runs_print_their_mean_and_half_range():
    runs = [{'occ4d/AQ': 4.0, 'occ4d/STQ': 10.0}, {'occ4d/AQ': 6.0}]
    table = _module().metric_table({'LaGS': runs, 'One': {'AQ': 1.0}}, keys=('AQ', 'STQ', 'IoU'))
    lines = table.splitlines()
    assert lines[1].split() == ['AQ', '5.00', '±', '1.00', '1.00']
    assert lines[2].split() == ['STQ', '10.00', '±', '0.00', '-']  # only the run that has it
    assert lines[3].split() == ['IoU', '-', '-']
