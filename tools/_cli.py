"""Argument handling shared by the tools (``train.py``, ``test.py``, and the inferencer's tools).

Kept free of torch / mmengine imports so that ``--device cpu`` can hide the GPUs before
mmengine picks its device (it does so when first imported).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from collections.abc import Iterator

# mmengine.config does not import torch, so --device can still take effect afterwards.
from mmengine.config import DictAction

LAUNCHERS = ('none', 'pytorch', 'slurm', 'mpi')


def add_common_args(parser: argparse.ArgumentParser) -> None:
    """Adds the flags that mmdet3d users know from its train.py / test.py."""
    parser.add_argument('--work-dir', help='directory for logs and checkpoints')
    parser.add_argument(
        '--cfg-options',
        nargs='+',
        action=DictAction,
        metavar='KEY=VALUE',
        help='override config entries, e.g. train_dataloader.batch_size=2 (mmengine DictAction syntax)',
    )
    parser.add_argument('--launcher', choices=LAUNCHERS, default='none', help='job launcher')
    # torch.distributed.launch passes --local-rank (torch >= 2.0) or --local_rank (older).
    parser.add_argument('--local_rank', '--local-rank', type=int, default=0)
    parser.add_argument(
        '--device',
        choices=('auto', 'cpu', 'cuda'),
        default='auto',
        help="'cpu' hides every GPU (CUDA_VISIBLE_DEVICES=-1); 'auto' uses CUDA when present",
    )
    parser.add_argument(
        '--gpus',
        type=int,
        default=None,
        help='number of GPUs (mim passes it); 0 means CPU. With --launcher none at most 1 is used',
    )
    parser.add_argument(
        '--allow-partial-load',
        action='store_true',
        help='load a checkpoint whose keys or shapes do not all fit the model (each difference is '
        'logged; mismatched tensors keep their initial values). Default: refuse it, listing them',
    )


def apply_device_args(args: argparse.Namespace) -> None:
    """Sets the process environment from --device / --gpus / --local-rank before any torch import."""
    if 'torch' in sys.modules and (args.device == 'cpu' or args.gpus == 0):
        # Too late to hide GPUs from an already-imported torch: fail loudly rather than train
        # on a device the user did not ask for.
        import torch

        if torch.cuda.is_available():
            raise RuntimeError('--device cpu / --gpus 0 must be applied before torch is imported')
    if args.device == 'cpu' or args.gpus == 0:
        os.environ['CUDA_VISIBLE_DEVICES'] = '-1'
    if args.gpus is not None and args.gpus > 1 and args.launcher == 'none':
        raise SystemExit(
            f'--gpus {args.gpus} with --launcher none would use one GPU only; '
            'use tools/dist_train.sh or --launcher pytorch (torchrun --nproc_per_node N)'
        )
    if 'LOCAL_RANK' not in os.environ:
        os.environ['LOCAL_RANK'] = str(args.local_rank)


def load_config(args: argparse.Namespace):
    """Loads the config, applies --cfg-options and the launcher; returns an mmengine Config."""
    from mmengine.config import Config

    if not os.path.isfile(args.config):
        raise SystemExit(f'config file {args.config!r} does not exist')
    cfg = Config.fromfile(args.config)
    if args.cfg_options:
        with exit_on_config_errors():
            merge_cfg_options(cfg, args.cfg_options, args.config)
    cfg.launcher = args.launcher
    if getattr(args, 'allow_partial_load', False):
        cfg.load_from_partial = dict(allow_all=True)
    return cfg


@contextlib.contextmanager
def exit_on_user_errors() -> Iterator[None]:
    """Turns the errors that name their cause (non-finite training, a checkpoint that does not fit
    or cannot be read) into ``SystemExit`` with that message, without a traceback."""
    from lags.apis.config_checks import ConfigOverrideError
    from lags.engine import CheckpointMismatchError, CheckpointReadError, LaGSNonFiniteError

    try:
        yield
    except (LaGSNonFiniteError, CheckpointMismatchError, CheckpointReadError, ConfigOverrideError) as exc:
        raise SystemExit(f'error: {exc}') from None


def merge_cfg_options(cfg, options: dict | None, source: str):
    """``cfg.merge_from_dict(options)`` after refusing keys it would ignore (a typo, a base-config
    variable already substituted): ``lags.apis.config_checks``."""
    from lags.apis.config_checks import merge_cfg_options as merge

    return merge(cfg, options, source)


@contextlib.contextmanager
def exit_on_config_errors() -> Iterator[None]:
    """A refused override or component argument becomes ``SystemExit`` with its message."""
    from lags.apis.config_checks import ConfigOverrideError

    try:
        yield
    except ConfigOverrideError as exc:
        raise SystemExit(f'error: {exc}') from None


def resolve_work_dir(cfg, args: argparse.Namespace) -> None:
    """--work-dir beats the config's work_dir, which beats ./work_dirs/<config name>."""
    if args.work_dir is not None:
        cfg.work_dir = args.work_dir
    elif cfg.get('work_dir', None) is None:
        cfg.work_dir = os.path.join('./work_dirs', os.path.splitext(os.path.basename(args.config))[0])


def build_runner(cfg):
    """Builds ``cfg.runner_type`` from mmengine's root RUNNERS (default: ``LaGSRunner``)."""
    from mmengine.registry import RUNNERS

    import lags  # noqa: F401  (registers LaGSRunner and the checkpoint loader)
    from lags.apis.config_checks import check_component_args

    if 'runner_type' not in cfg:
        cfg.runner_type = 'LaGSRunner'
    with exit_on_config_errors():
        # hook and loop arguments are otherwise first used after an epoch (a CheckpointHook typo)
        check_component_args(cfg, cfg.filename or 'the config')
    return RUNNERS.build(cfg)


def add_inference_model_args(parser: argparse.ArgumentParser) -> None:
    """The model arguments of the inferencer's tools: CONFIG, optional CHECKPOINT, --device,
    --cfg-options."""
    parser.add_argument('config', help='config file')
    parser.add_argument('checkpoint', nargs='?', default=None, help='checkpoint (default: fresh weights)')
    parser.add_argument('--device', default='cpu', help="'cpu', 'cuda' or 'cuda:i'")
    parser.add_argument('--cfg-options', nargs='+', action=DictAction, metavar='KEY=VALUE')


def check_frame_count(value: int | None, flag: str) -> None:
    """A frame-count flag is None (all frames) or >= 1: a negative count would slice off frames from
    the end (``frames[:-1]`` drops the last) and 0 would run nothing."""
    if value is not None and value < 1:
        raise SystemExit(
            f'error: {flag} {value}: give a positive number of frames, or leave {flag} out for all frames'
        )


def hide_gpus_for_cpu(device: str) -> None:
    """``--device cpu`` hides every GPU before torch is imported (the tools import it lazily)."""
    if device == 'cpu':
        os.environ.setdefault('CUDA_VISIBLE_DEVICES', '-1')
