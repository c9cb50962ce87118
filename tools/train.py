"""Train a LaGS model: ``python tools/train.py CONFIG [--work-dir DIR] [--resume [CKPT]] ...``.

The flags are mmdet3d's, plus ``--device cpu`` / ``--gpus N`` (what ``mim train ... --gpus 0``
passes). Distributed: ``tools/dist_train.sh CONFIG 8`` (torchrun, NCCL) or, on CPU,
``torchrun --nproc_per_node 2 tools/train.py CONFIG --launcher pytorch`` (gloo).
"""

from __future__ import annotations

import argparse
import os.path as osp
import sys

sys.path.insert(0, osp.dirname(osp.abspath(__file__)))
from _cli import (
    add_common_args,
    apply_device_args,
    build_runner,
    exit_on_user_errors,
    load_config,
    resolve_work_dir,
)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description='Train a LaGS model')
    parser.add_argument('config', help='train config file path')
    parser.add_argument(
        '--amp',
        action='store_true',
        help='bf16 mixed precision (LaGSBF16OptimWrapper, works on CPU and GPU)',
    )
    parser.add_argument('--auto-scale-lr', action='store_true', help='scale the lr by the total batch size')
    parser.add_argument(
        '--resume',
        nargs='?',
        type=str,
        const='auto',
        help='resume from CKPT, or from the latest checkpoint in the work dir when no path is given',
    )
    add_common_args(parser)
    return parser.parse_args(argv)


def configure(cfg, args: argparse.Namespace):
    resolve_work_dir(cfg, args)
    if args.amp:
        wrapper = cfg.optim_wrapper.get('type', 'OptimWrapper')
        if wrapper in ('OptimWrapper', 'AmpOptimWrapper'):
            cfg.optim_wrapper.type = 'LaGSBF16OptimWrapper'
            for key in ('loss_scale', 'dtype'):
                cfg.optim_wrapper.pop(key, None)
        elif wrapper != 'LaGSBF16OptimWrapper':
            raise SystemExit(f'--amp cannot convert optim_wrapper.type={wrapper!r}; set it in the config')
    if args.auto_scale_lr:
        if 'auto_scale_lr' not in cfg or 'base_batch_size' not in cfg.auto_scale_lr:
            raise SystemExit(
                '--auto-scale-lr needs auto_scale_lr=dict(enable=..., base_batch_size=N) in the config'
            )
        cfg.auto_scale_lr.enable = True
    if args.resume == 'auto':
        cfg.resume = True
        cfg.load_from = None
    elif args.resume is not None:
        cfg.resume = True
        cfg.load_from = args.resume
    return cfg


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    apply_device_args(args)
    cfg = configure(load_config(args), args)
    from lags.apis.config_checks import ConfigOverrideError, check_trains_something

    try:
        check_trains_something(cfg, args.config)
    except ConfigOverrideError as exc:
        raise SystemExit(f'error: {exc}') from None
    runner = build_runner(cfg)
    with exit_on_user_errors():
        runner.train()


if __name__ == '__main__':
    main()
