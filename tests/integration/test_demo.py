"""`make demo`'s pipeline end to end (tools/demo.sh); LaGS should track better than Per-Frame (see the end).

About 26 minutes on two cores: the synthetic world, stage 1 (30 epochs), stage 2 (8 epochs of 3-frame
clips), tests of LaGS and of the Per-Frame baseline with the same weights, the association
baselines of Table I on the stage-1 model, the tables, the tracking report, renderings.
"""

from __future__ import annotations

import json
import os
import os.path as osp

import pytest

from tests.conftest import PYTHON, REPO_ROOT, run_cli


@pytest.mark.demo
def test_demo_lags_tracks_better_than_per_frame(tmp_path):
    env = dict(
        os.environ, DEMO_DIR=str(tmp_path / 'demo'), DATA_DIR=str(tmp_path / 'synthetic'), PYTHON=PYTHON
    )
    proc = run_cli(['bash', osp.join(REPO_ROOT, 'tools', 'demo.sh')], env=env, timeout=3600)
    metrics = {}
    for name in ('lags', 'perframe'):
        with open(tmp_path / 'demo' / f'metrics_{name}.json') as f:
            metrics[name] = json.load(f)
    lags, per_frame = metrics['lags'], metrics['perframe']
    # Stage 1 learned the scene (majority-class prediction scores mIoU < 1 on these scenes).
    assert lags['occ4d/mIoU'] > 15.0
    assert 'LaGS' in proc.stdout and 'Per-Frame' in proc.stdout
    # Table I analogue: the association baselines on the one stage-1 model.
    s1 = {}
    for name in ('perframe', 'minvis', 'ctvis', 'lca', 'ab3dmot'):
        with open(tmp_path / 'demo' / f'metrics_s1_{name}.json') as f:
            s1[name] = json.load(f)
    # Association only renames instances: the semantics, hence mIoU and IoU, are the same for all.
    for name, result in s1.items():
        for key in ('occ4d/mIoU', 'occ4d/IoU'):
            assert result[key] == pytest.approx(s1['perframe'][key]), (name, key, result, s1['perframe'])
    # Linking instances over time never loses to fresh ids every frame on the same masks.
    for name in ('lca', 'ab3dmot'):
        assert s1[name]['occ4d/AQ'] >= s1['perframe']['occ4d/AQ'], (name, s1)
    for row in ('MinVIS', 'CTVIS', '4D-LCA', 'AB3DMOT'):
        assert row in proc.stdout
    renders = sorted(os.listdir(tmp_path / 'demo' / 'renders'))
    assert renders and all(r.endswith('.png') for r in renders)
    report = json.loads((tmp_path / 'demo' / 'track_report.json').read_text())
    assert set(report) >= {'LaGS', 'Per-Frame', '4D-LCA'}, sorted(report)
    # The same weights: only the association differs, so tracking by attention must raise AQ and
    # STQ over fresh ids every frame (relations, never values: README "CPU benchmark").
    keys = ('occ4d/STQ', 'occ4d/AQ', 'occ4d/STQ_1', 'occ4d/mIoU_things')
    numbers = f'LaGS {[round(lags[k], 2) for k in keys]} vs Per-Frame ' + str(
        [round(per_frame[k], 2) for k in keys]
    )
    assert lags['occ4d/AQ'] > per_frame['occ4d/AQ'], numbers
    assert lags['occ4d/STQ'] > per_frame['occ4d/STQ'], numbers
