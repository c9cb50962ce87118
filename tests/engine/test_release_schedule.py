"""The release's training recipe (configs/_base_/schedules/release_onecycle_12e.py): the composed
learning-rate curve built by mmengine's scheduler machinery, and the EMA hook mmengine builds."""

from __future__ import annotations

import math
import os.path as osp
from types import SimpleNamespace

import pytest
import torch
from mmengine.config import Config
from mmengine.hooks import EMAHook, ParamSchedulerHook
from mmengine.model import ExponentialMovingAverage
from mmengine.registry import HOOKS, PARAM_SCHEDULERS, init_default_scope

import lags  # noqa: F401  (registers LaGSOneCycleLR)
from tests.conftest import REPO_ROOT

SCHEDULE = osp.join(REPO_ROOT, 'configs', '_base_', 'schedules', 'release_onecycle_12e.py')
init_default_scope('mmdet3d')


def _optimizer(lrs=(2e-4, 2e-5)):
    groups = [dict(params=[torch.nn.Parameter(torch.zeros(1))], lr=lr) for lr in lrs]
    return torch.optim.AdamW(groups, lr=lrs[0], weight_decay=0.01)


def _lr_curve(scheduler_cfgs, optimizer, epochs: int, iters_per_epoch: int) -> list[list[float]]:
    """The lr of every group at each training iteration, stepping the schedulers like mmengine's
    ParamSchedulerHook does (iteration-based ones after each iteration, epoch-based ones after each
    epoch)."""
    schedulers = [PARAM_SCHEDULERS.build(dict(cfg, optimizer=optimizer)) for cfg in scheduler_cfgs]
    runner = SimpleNamespace(param_schedulers=schedulers)
    hook = ParamSchedulerHook()
    curve = []
    for _ in range(epochs):
        for i in range(iters_per_epoch):
            curve.append([g['lr'] for g in optimizer.param_groups])
            optimizer.step()
            hook.after_train_iter(runner, batch_idx=i)
        hook.after_train_epoch(runner)
    return curve


def _release_lr(peak: float, it: int, iters_per_epoch: int, epochs: int, warmup: int, start: float) -> float:
    """The release's lr at iteration ``it``, from its definition: torch OneCycleLR(total_steps =
    epochs + 1, pct_start = 1 / epochs, cos, div_factor 1, final_div_factor 1e3) stepped once per
    epoch, times torch LinearLR(start_factor, total_iters=warmup) stepped every iteration (warm-up
    inside the first epoch)."""
    epoch = it // iters_per_epoch
    total = epochs + 1
    rise_end = (1.0 / epochs) * total - 1.0  # torch's phase-1 end step
    low = peak / 1e3
    if epoch <= rise_end:
        onecycle = peak  # rising from peak / div_factor = peak to peak
    else:
        pct = (epoch - rise_end) / (total - 1 - rise_end)
        onecycle = low + (peak - low) * (1.0 + math.cos(math.pi * pct)) / 2.0
    warm = start + (1.0 - start) * min(it, warmup) / warmup
    return onecycle * warm


def _scaled(cfg_schedulers, warmup: int, epochs: int):
    """The release schedulers with a shorter warm-up and run, everything else as configured."""
    onecycle, linear = (dict(c) for c in cfg_schedulers)
    onecycle.update(total_steps=epochs + 1, pct_start=1.0 / epochs, end=epochs)
    linear.update(end=warmup + 1)
    return [onecycle, linear]


def test_release_schedule_values_match_the_release():
    cfg = Config.fromfile(SCHEDULE)
    onecycle, linear = cfg.param_scheduler
    assert onecycle.type == 'LaGSOneCycleLR' and onecycle.by_epoch is True
    assert 'convert_to_iter_based' not in onecycle
    assert onecycle.total_steps == cfg.max_epochs + 1 == 13
    assert onecycle.pct_start == pytest.approx(1.0 / 12)
    assert (onecycle.div_factor, onecycle.final_div_factor, onecycle.anneal_strategy) == (1.0, 1e3, 'cos')
    assert linear.type == 'LinearLR' and linear.by_epoch is False
    assert linear.start_factor == pytest.approx(1.0 / 3.0) and linear.end_factor == 1.0
    assert (linear.begin, linear.end) == (0, 501)
    assert cfg.train_cfg.max_epochs == 12
    assert cfg.optim_wrapper.optimizer.lr == 2e-4
    assert cfg.optim_wrapper.paramwise_cfg.custom_keys.img_backbone.lr_mult == 0.1
    assert cfg.sync_bn == 'torch'


@pytest.mark.parametrize('iters_per_epoch', [9, 13])
def test_composed_lr_curve_small_run(iters_per_epoch):
    """4 epochs, a 6-iteration warm-up: every iteration's lr (both groups) equals the hand formula."""
    cfg = Config.fromfile(SCHEDULE)
    epochs, warmup = 4, 6
    opt = _optimizer()
    curve = _lr_curve(_scaled(cfg.param_scheduler, warmup, epochs), opt, epochs, iters_per_epoch)
    for it, lrs in enumerate(curve):
        for peak, lr in zip((2e-4, 2e-5), lrs):
            want = _release_lr(peak, it, iters_per_epoch, epochs, warmup, 1.0 / 3.0)
            assert lr == pytest.approx(want, rel=1e-12, abs=0.0), (it, lr, want)
    # spot values by hand: a third of the peak first, the peak after the warm-up and to the end of
    # epoch 0, then epoch 1 at the cosine of OneCycle(total_steps=5, pct_start=1/4)'s step 1
    assert curve[0][0] == pytest.approx(2e-4 / 3)
    assert curve[warmup][0] == pytest.approx(2e-4)
    assert curve[iters_per_epoch - 1][0] == pytest.approx(2e-4)
    pct = (1 - 0.25) / (4 - 0.25)  # epoch 1 of total_steps 5, rise end 5/4 - 1
    assert curve[iters_per_epoch][0] == pytest.approx(
        2e-7 + (2e-4 - 2e-7) * (1 + math.cos(math.pi * pct)) / 2
    )


def test_composed_lr_curve_release_sizes():
    """The configured schedulers themselves (500 warm-up iterations, 12 epochs), 600 iterations/epoch."""
    cfg = Config.fromfile(SCHEDULE)
    iters = 600
    opt = _optimizer()
    curve = _lr_curve(cfg.param_scheduler, opt, cfg.max_epochs, iters)
    for it in (0, 1, 250, 499, 500, 501, 599, 600, 1800, 6599, 12 * iters - 1):
        for peak, lr in zip((2e-4, 2e-5), curve[it]):
            want = _release_lr(peak, it, iters, 12, 500, 1.0 / 3.0)
            assert lr == pytest.approx(want, rel=1e-12, abs=0.0), (it, lr, want)
    # epoch 0 after the warm-up runs at the peak, the last epoch ends near peak / 1e3 (not below)
    assert curve[500][0] == pytest.approx(2e-4)
    assert curve[-1][0] == pytest.approx(_release_lr(2e-4, 11 * iters, iters, 12, 500, 1 / 3))
    assert 2e-7 < curve[-1][0] < 2e-5


def test_pct_start_validation_and_default_unchanged():
    from lags.engine.param_scheduler import LaGSOneCycleLR

    with pytest.raises(ValueError, match='pct_start'):
        LaGSOneCycleLR(_optimizer(), total_steps=13, pct_start=1.5, end=12)
    # without pct_start the warm-up length still sets it (the existing behaviour)
    sched = LaGSOneCycleLR(_optimizer(), warmup_iters=10, total_steps=100, end=100)
    assert sched._schedule_phases[0]['end_step'] == pytest.approx(0.1 * 100 - 1)


def test_ema_hook_is_built_with_the_release_values():
    cfg = Config.fromfile(SCHEDULE)
    (hook_cfg,) = cfg.custom_hooks
    hook = HOOKS.build(hook_cfg)
    assert isinstance(hook, EMAHook)
    assert hook.begin_iter == 3001 and not hook.enabled_by_epoch
    model = torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.BatchNorm1d(2))
    runner = SimpleNamespace(model=model)
    hook.before_run(runner)
    ema = hook.ema_model
    assert isinstance(ema, ExponentialMovingAverage)
    assert ema.momentum == pytest.approx(1.0 - 0.999)
    assert ema.update_buffers is True
    # BN running statistics are averaged, not copied
    assert '1.running_mean' in ema.avg_parameters


def test_ema_hook_starts_like_the_release():
    """The release (torch AveragedModel via EMAWeightAveraging(update_starting_at_step=S)) copies
    the weights at step S (0-based) and averages from step S + 1; mmengine's hook with begin_iter =
    S + 1 does the same (here S = 3, decay 0.5, a scalar weight and a BN running mean)."""
    cfg = Config.fromfile(SCHEDULE)
    hook_cfg = dict(cfg.custom_hooks[0], momentum=0.5, begin_iter=4)
    hook = HOOKS.build(hook_cfg)
    model = torch.nn.BatchNorm1d(1)
    runner = SimpleNamespace(model=model, iter=0)
    hook.before_run(runner)
    values = [float(v) for v in (1.0, 2.0, 4.0, 8.0, 16.0, 32.0)]
    ema_weight = None
    for it, v in enumerate(values):
        with torch.no_grad():
            model.weight.fill_(v)
            model.running_mean.fill_(-v)
        runner.iter = it
        hook.after_train_iter(runner, batch_idx=it)
        # release: no average before step 3; a copy at step 3; then 0.5 * avg + 0.5 * current
        if it == 3:
            ema_weight = v
        elif it > 3:
            ema_weight = 0.5 * ema_weight + 0.5 * v
        got_w = float(hook.ema_model.module.weight)
        got_m = float(hook.ema_model.module.running_mean)
        if ema_weight is None:
            assert got_w == v  # mmengine keeps the average equal to the weights before it starts
        else:
            assert got_w == pytest.approx(ema_weight) and got_m == pytest.approx(-ema_weight)
    assert ema_weight == pytest.approx(0.5 * (0.5 * 8.0 + 0.5 * 16.0) + 0.5 * 32.0)


def test_recipe_trains_the_toy_model_under_lags_runner(tmp_path, monkeypatch):
    """The recipe (epoch-stepped OneCycle + iteration LinearLR, EMAHook, sync_bn) in a real run of
    tools/train.py (toy model, 2 epochs of 8 iterations, shortened warm-up and EMA start): the run
    ends at the lr of its last epoch (the OneCycle does not step past ``end``), and the checkpoint
    carries the EMA state."""
    from tests.engine._runs import HERE, TOY_CONFIG, run_tool

    monkeypatch.syspath_prepend(HERE)
    release = Config.fromfile(SCHEDULE)
    cfg = Config.fromfile(TOY_CONFIG)
    epochs, warmup = 2, 4
    cfg.param_scheduler = _scaled(release.param_scheduler, warmup, epochs)
    cfg.custom_hooks = [dict(release.custom_hooks[0], begin_iter=6)]
    cfg.sync_bn = release.sync_bn
    cfg.train_cfg.max_epochs = epochs
    path = str(tmp_path / 'recipe.py')
    cfg.dump(path)
    assert run_tool('train', path, '--work-dir', str(tmp_path / 'run')) is None
    ckpt = torch.load(str(tmp_path / 'run' / f'epoch_{epochs}.pth'), map_location='cpu', weights_only=False)
    assert 'ema_state_dict' in ckpt
    assert ckpt['ema_state_dict']['steps'] == 2 * 8 - 5  # updated from iteration 5 (0-based) on
    lr = ckpt['optimizer']['param_groups'][0]['lr']
    assert lr == pytest.approx(_release_lr(0.05, epochs * 8 - 1, 8, epochs, warmup, 1.0 / 3.0), rel=1e-9)
    assert lr == pytest.approx(0.05 * 0.75 + 5e-5 * 0.25)  # cos(pi / 3) of OneCycle(3 steps)'s step 1
