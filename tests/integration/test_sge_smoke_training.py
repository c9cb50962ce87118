"""The SGE smoke configs for real: f1p7 trains on warm-up clips of the tiny synthetic world, then f3p5
trains from its checkpoint, the fine-Gaussian memory carried from the warm-up into every supervised
frame and, at validation, through each scene (reset at its start).

In-process runs (the runner built as tools/train.py builds it) so that a hook can watch the encoder's
streaming output and the losses of every iteration.
"""

from __future__ import annotations

import importlib.util
import math
import os.path as osp
import sys

import torch
from mmengine.config import Config
from mmengine.hooks import Hook

from tests.conftest import REPO_ROOT

# The tiny synthetic world of the LaGS smoke test (4 scenes x 3 frames, 2 for validation).
from tests.integration.test_smoke_training import world  # noqa: F401

F1P7 = osp.join(REPO_ROOT, 'configs', 'sge', 'sge-smoke_r18_1xb1-2e_synthetic-f1p7.py')
F3P5 = osp.join(REPO_ROOT, 'configs', 'sge', 'sge-smoke_r18_1xb1-2e_synthetic-f3p5.py')


def _cli():
    """tools/_cli.py (build_runner: the runner tools/train.py builds)."""
    name = '_lags_tool__cli'
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, osp.join(REPO_ROOT, 'tools', '_cli.py'))
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        sys.modules[name] = module
    return sys.modules[name]


class _Watch(Hook):
    """Records the loss of every iteration and, per encoder call, (training?, memory size, temporal
    Gaussians in, fresh Gaussians): warm-up frames run in eval mode, supervised frames in train mode."""

    def __init__(self) -> None:
        self.losses: list[float] = []
        self.depth: list[float] = []
        self.frames: list[tuple[bool, int, int, int]] = []
        self.loaded: dict[str, torch.Tensor] = {}

    def before_train(self, runner) -> None:
        model = runner.model
        self.loaded = {k: v.detach().clone() for k, v in model.state_dict().items()}

        def record(module, args, out) -> None:
            self.frames.append(
                (module.training, len(out.memory[0]), out.num_temporal[0], int(out.fresh_mask[0].sum()))
            )

        self._handle = model.encoder.register_forward_hook(record)

    def after_train_iter(self, runner, batch_idx, data_batch=None, outputs=None) -> None:
        # the SGE losses are part of every iteration's total
        assert {'loss_gaussian_depth', 'loss_gaussian_fov'} <= set(outputs), sorted(outputs)
        self.losses.append(float(outputs['loss'].detach()))
        self.depth.append(float(outputs['loss_gaussian_depth'].detach()))

    def after_train(self, runner) -> None:
        self._handle.remove()


def _train(config: str, root: str, work_dir: str, **options) -> _Watch:
    cfg = Config.fromfile(config)
    data = {f'{split}_dataloader.dataset.data_root': f'{root}/' for split in ('train', 'val', 'test')}
    cfg.merge_from_dict(
        {
            **data,
            # one epoch of the 2 training scenes (6 clips); mmengine validates after the last epoch
            'train_cfg.max_epochs': 1,
            'param_scheduler.0.end': 1,
            'default_hooks.checkpoint.interval': 1,
            'default_hooks.logger.interval': 1,
            'experiment_name': osp.basename(work_dir),
            **options,
        }
    )
    cfg.work_dir = work_dir
    runner = _cli().build_runner(cfg)
    watch = _Watch()
    runner.register_hook(watch, priority='LOWEST')
    runner.train()
    return watch


def _check_stream(watch: _Watch, cfg: Config) -> None:
    budget = cfg.model.encoder.streams.fine.num_points
    enc = cfg.model.encoder
    supervised = [f for f in watch.frames if f[0]]
    warmups = [f for f in watch.frames if not f[0]]
    assert len(supervised) >= len(watch.losses) and warmups, watch.frames
    for _, size, temporal, fresh in watch.frames:
        assert size == budget, watch.frames  # the memory never exceeds (and refills to) the budget
        assert fresh == budget - temporal >= enc.min_fresh, watch.frames
        assert temporal <= enc.pruning.max_kept, watch.frames
    # every supervised frame follows a warm-up frame: it starts from a memory of temporal Gaussians
    assert all(temporal > 0 for _, _, temporal, _ in supervised), supervised


def _check_losses(losses: list[float]) -> None:
    assert losses and all(math.isfinite(v) for v in losses), losses
    half = max(len(losses) // 2, 1)
    first, last = sum(losses[:half]) / half, sum(losses[-half:]) / half
    assert last <= 1.5 * first, losses  # decreasing, or at least not exploding


def test_sge_f1p7_then_f3p5_from_its_checkpoint(world, tmp_path):  # noqa: F811
    f1p7, f3p5 = Config.fromfile(F1P7), Config.fromfile(F3P5)
    assert f1p7.model.encoder.streams.fine.num_points == f1p7.sge_smoke_budget
    torch.manual_seed(0)
    first = _train(F1P7, world, str(tmp_path / 'f1p7'))
    _check_losses(first.losses)
    assert all(math.isfinite(v) for v in first.depth), first.depth
    _check_stream(first, f1p7)
    ckpt = tmp_path / 'f1p7' / 'epoch_1.pth'
    assert ckpt.is_file()

    second = _train(F3P5, world, str(tmp_path / 'f3p5'), load_from=str(ckpt))
    _check_losses(second.losses)
    assert all(math.isfinite(v) for v in second.depth), second.depth
    _check_stream(second, f3p5)
    # f3p5 starts from the f1p7 weights (the refiner and the instance query features fresh)
    state = torch.load(ckpt, map_location='cpu', weights_only=False)['state_dict']
    fresh = tuple(f3p5.load_from_partial.allow_missing)
    assert set(second.loaded) - set(state) and all(
        k.startswith(fresh) for k in set(second.loaded) - set(state)
    )
    for key, value in state.items():
        torch.testing.assert_close(second.loaded[key], value, rtol=0, atol=0, msg=key)
    # f3p5's supervised frames come 3 per clip after its warm-up
    supervised = sum(f[0] for f in second.frames)
    assert supervised == 3 * len(second.losses)
    # The run ends with validation, frame by frame over the 2 validation scenes of 3 frames: the
    # memory starts empty at each scene start and is carried to the scene's later frames.
    for run in (first, second):
        temporal = [f[2] for f in run.frames[-6:]]
        assert not any(f[0] for f in run.frames[-6:]), run.frames
        assert temporal[0] == temporal[3] == 0 and min(temporal[1:3] + temporal[4:]) > 0, temporal
