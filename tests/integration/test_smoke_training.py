"""The smoke configs for real: data -> stage 1 -> stage 2 -> test, single process and 2-process gloo.

A tiny synthetic world (4 scenes x 3 frames, 2 for validation) keeps this to a few iterations per
run; the point is the plumbing of the real model: clip training, checkpoints between stages,
sequential tracking inference under DDP, and a distributed metric that equals the single-process one.
"""

from __future__ import annotations

import json
import os.path as osp
import socket

import pytest

from tests.conftest import PYTHON, REPO_ROOT, run_cli

S1 = osp.join(REPO_ROOT, 'configs', 'lags', 'lags-smoke_r18_1xb1-30e_synthetic-stage1.py')
S2 = osp.join(REPO_ROOT, 'configs', 'lags', 'lags-smoke_r18_1xb1-8e_synthetic-stage2.py')
TRAIN = osp.join(REPO_ROOT, 'tools', 'train.py')
TEST = osp.join(REPO_ROOT, 'tools', 'test.py')


def _port() -> int:
    with socket.socket() as sock:
        sock.bind(('127.0.0.1', 0))
        return sock.getsockname()[1]


def _torchrun(*args: str) -> list[str]:
    return [
        PYTHON,
        '-m',
        'torch.distributed.run',
        '--nproc_per_node',
        '2',
        '--master_port',
        str(_port()),
        *args,
    ]


@pytest.fixture(scope='module')
def world(tmp_path_factory) -> str:
    root = tmp_path_factory.mktemp('world')
    run_cli(
        [
            PYTHON,
            osp.join(REPO_ROOT, 'tools', 'create_synthetic_data.py'),
            '--out',
            str(root),
            '--scenes',
            '4',
            '--frames',
            '3',
            '--val-scenes',
            '2',
            '--seed',
            '3',
            '--grid',
            '40',
            '40',
            '8',
            '--range',
            '-8',
            '-8',
            '-1',
            '8',
            '8',
            '2.2',
            '--image-size',
            '64',
            '112',
        ]
    )
    return str(root)


def _data_opts(world: str) -> list[str]:
    return [f'{split}_dataloader.dataset.data_root={world}/' for split in ('train', 'val', 'test')]


@pytest.fixture(scope='module')
def stage1_ckpt(world, tmp_path_factory) -> str:
    work = tmp_path_factory.mktemp('s1')
    run_cli(
        [
            PYTHON,
            TRAIN,
            S1,
            '--work-dir',
            str(work),
            '--device',
            'cpu',
            '--cfg-options',
            *_data_opts(world),
            'train_cfg.max_epochs=1',
            'train_cfg.val_interval=5',
            'param_scheduler.0.end=1',
        ]
    )
    return str(work / 'epoch_1.pth')


def _metrics(path) -> dict:
    with open(path) as f:
        return json.load(f)


def test_stage1_trains_in_two_gloo_processes(world, tmp_path):
    run_cli(
        _torchrun(
            TRAIN,
            S1,
            '--launcher',
            'pytorch',
            '--work-dir',
            str(tmp_path),
            '--cfg-options',
            *_data_opts(world),
            'train_cfg.max_epochs=1',
            'train_cfg.val_interval=1',
            'param_scheduler.0.end=1',
        )
    )
    assert osp.isfile(tmp_path / 'epoch_1.pth')


def test_stage2_from_stage1_and_distributed_tracking_test_equals_single_process(world, stage1_ckpt, tmp_path):
    run_cli(
        [
            PYTHON,
            TRAIN,
            S2,
            '--work-dir',
            str(tmp_path / 's2'),
            '--device',
            'cpu',
            '--cfg-options',
            *_data_opts(world),
            f'load_from={stage1_ckpt}',
            'train_cfg.max_epochs=1',
            'train_cfg.val_interval=5',
            'param_scheduler.0.end=1',
        ]
    )
    ckpt = str(tmp_path / 's2' / 'epoch_1.pth')
    single, double = tmp_path / 'single.json', tmp_path / 'double.json'
    run_cli(
        [
            PYTHON,
            TEST,
            S2,
            ckpt,
            '--work-dir',
            str(tmp_path / 't1'),
            '--device',
            'cpu',
            '--out-metrics',
            str(single),
            '--cfg-options',
            *_data_opts(world),
            f'test_evaluator.save_dir={tmp_path / "pred1"}',
        ]
    )
    # Two validation scenes: each rank runs one whole scene in order.
    run_cli(
        _torchrun(
            TEST,
            S2,
            ckpt,
            '--launcher',
            'pytorch',
            '--work-dir',
            str(tmp_path / 't2'),
            '--out-metrics',
            str(double),
            '--cfg-options',
            *_data_opts(world),
            f'test_evaluator.save_dir={tmp_path / "pred2"}',
        )
    )
    one, two = _metrics(single), _metrics(double)
    assert one.keys() == two.keys() and 'occ4d/STQ' in one
    for key in one:
        assert one[key] == pytest.approx(two[key], abs=1e-9, nan_ok=True), key
    # Tracking ids written by the two runs are identical frame by frame (sequential per scene).
    import numpy as np

    files = sorted(p.relative_to(tmp_path / 'pred1') for p in (tmp_path / 'pred1').rglob('*.npz'))
    assert files and files == sorted(
        p.relative_to(tmp_path / 'pred2') for p in (tmp_path / 'pred2').rglob('*.npz')
    )
    for rel in files:
        a, b = np.load(tmp_path / 'pred1' / rel), np.load(tmp_path / 'pred2' / rel)
        np.testing.assert_array_equal(a['pano_inst'], b['pano_inst'])
        np.testing.assert_array_equal(a['pano_sem'], b['pano_sem'])
