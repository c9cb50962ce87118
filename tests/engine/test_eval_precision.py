"""``LaGSTestLoop`` / ``LaGSValLoop``: the release's evaluation precision (bf16 autocast, TF32) as a
config option, checked on CPU (where bf16 autocast works) with a model that records what it ran under."""

from __future__ import annotations

import importlib
import itertools
import os
import os.path as osp

import pytest
import torch
from mmdet3d.registry import LOOPS, MODELS
from mmengine.config import Config

import lags  # noqa: F401  (registration)
from lags.engine import LaGSRunner
from tests.conftest import REPO_ROOT

HERE = osp.join(REPO_ROOT, 'tests', 'engine')
TOY_CONFIG = osp.join(HERE, 'configs', 'toy_config.py')
CONFIGS = osp.join(REPO_ROOT, 'configs', 'lags')
_run_ids = itertools.count()


@pytest.fixture
def probe_model(monkeypatch) -> str:
    """Registers ``LaGSPrecisionProbeModel``: the toy regression (``toy_components``, imported as the
    other engine tests do), whose every forward records (autocast on, autocast dtype, output dtype,
    float32 matmul precision) into ``self.seen``."""
    monkeypatch.syspath_prepend(HERE)
    toy = importlib.import_module('toy_components')

    class LaGSPrecisionProbeModel(toy.LaGSToyModel):
        def __init__(self, **kwargs) -> None:
            super().__init__(**kwargs)
            self.seen: list[tuple[bool, torch.dtype, torch.dtype, str]] = []

        def forward(self, inputs, target=None, index=None, mode: str = 'tensor'):
            x = torch.stack(inputs) if isinstance(inputs, (list, tuple)) else inputs
            self.seen.append(
                (
                    torch.is_autocast_enabled('cpu'),
                    torch.get_autocast_dtype('cpu'),
                    self.linear(x).dtype,
                    torch.get_float32_matmul_precision(),
                )
            )
            return super().forward(inputs, target, index, mode)

    MODELS.register_module(name='LaGSPrecisionProbeModel', module=LaGSPrecisionProbeModel, force=True)
    return 'LaGSPrecisionProbeModel'


def _runner(tmp_path, model: str, **loop) -> LaGSRunner:
    cfg = Config.fromfile(TOY_CONFIG)
    cfg.model = dict(type=model, dim=4)
    cfg.work_dir = str(tmp_path)
    cfg.experiment_name = f'precision_{os.getpid()}_{next(_run_ids)}'  # a fresh logger / message hub
    cfg.test_cfg = dict(type='LaGSTestLoop', **loop)
    cfg.val_cfg = dict(type='LaGSValLoop', **loop)
    cfg.default_hooks.pop('nonfinite_guard', None)
    return LaGSRunner.from_cfg(cfg)


def test_bf16_autocast_switch_runs_test_and_val_forwards_under_autocast(tmp_path, probe_model):
    runner = _runner(tmp_path, probe_model, autocast='bf16', float32_matmul_precision='high')
    before = torch.get_float32_matmul_precision()
    metrics = runner.test()
    assert metrics['num_samples'] == 10  # every sample evaluated
    seen = runner.model.seen
    assert seen and all(s == (True, torch.bfloat16, torch.bfloat16, 'high') for s in seen), seen
    assert torch.get_float32_matmul_precision() == before  # restored after the run
    runner.model.seen.clear()
    runner.val()
    assert runner.model.seen and all(s[0] and s[2] == torch.bfloat16 for s in runner.model.seen)


def test_default_loops_stay_float32(tmp_path, probe_model):
    runner = _runner(tmp_path, probe_model)
    before = torch.get_float32_matmul_precision()
    runner.test()
    assert runner.model.seen and all(s[0] is False and s[2] == torch.float32 for s in runner.model.seen)
    assert all(s[3] == before for s in runner.model.seen)


def test_devices_restrict_the_switch_to_gpus(tmp_path, probe_model):
    """The paper configs' ``devices=('cuda',)``: a CPU run stays float32, the matmul precision untouched."""
    runner = _runner(
        tmp_path, probe_model, autocast='bf16', float32_matmul_precision='high', devices=('cuda',)
    )
    before = torch.get_float32_matmul_precision()
    runner.test()
    assert runner.model.seen and all(s[0] is False and s[2] == torch.float32 for s in runner.model.seen)
    assert all(s[3] == before for s in runner.model.seen)


@pytest.mark.parametrize(
    'kwargs, word',
    [
        (dict(autocast='bfloat'), 'autocast'),
        (dict(float32_matmul_precision='tf32'), 'float32_matmul_precision'),
    ],
)
def test_bad_options_are_refused_by_name(kwargs, word):
    with pytest.raises(ValueError, match=word):
        LOOPS.get('LaGSTestLoop')(runner=None, dataloader=None, evaluator=None, **kwargs)


@pytest.mark.parametrize(
    'name, autocast',
    [
        ('lags-2s_v99_8xb1-12e_occ3d-nus-panoptic-stage2.py', 'bf16'),
        ('lags-2s_r50_8xb1-12e_occ3d-nus-panoptic-stage1.py', 'bf16'),
        ('lags-2s_v99_8xb1-12e_occ3d-waymo-panoptic-stage2.py', None),
        ('lags-2s_r50_8xb1-12e_occ3d-waymo-panoptic-stage1.py', None),
    ],
)
def test_paper_configs_evaluate_with_the_release_precision(name, autocast):
    cfg = Config.fromfile(osp.join(CONFIGS, name))
    for key, loop in (('val_cfg', 'LaGSValLoop'), ('test_cfg', 'LaGSTestLoop')):
        assert cfg[key]['type'] == loop, key
        assert cfg[key]['autocast'] == autocast, key
        assert cfg[key]['float32_matmul_precision'] == 'high', key
        assert tuple(cfg[key]['devices']) == ('cuda',), key


@pytest.mark.parametrize(
    'name',
    [
        'lags-smoke_r18_1xb1-30e_synthetic-stage1.py',
        'lags-smoke_r18_1xb1-8e_synthetic-stage2.py',
        'lags-smoke_r18_1xb1-8e_synthetic-perframe.py',
    ],
)
def test_smoke_configs_evaluate_in_float32(name):
    cfg = Config.fromfile(osp.join(CONFIGS, name))
    for key in ('val_cfg', 'test_cfg'):
        assert cfg[key].get('autocast') is None and not cfg[key].get('fp16', False), key
