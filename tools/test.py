"""Evaluate a LaGS checkpoint: ``python tools/test.py CONFIG CHECKPOINT [--work-dir DIR] ...``.

Tracking inference is sequential: the test dataloader of every config keeps each scene whole
and in order on one rank, also under ``--launcher pytorch``.

The checkpoint must fit the model exactly (keys and shapes; the config's ``load_from_partial``
is for initialising training: its ``allow_missing`` / ``allow_all`` are ignored here, since scoring a
model with untrained parts gives wrong numbers). Only its ``allow_unexpected`` is kept: checkpoint
keys of modules the model does not have (e.g. the refiner of a stage-2 checkpoint scored by the
Per-Frame config) leave nothing untrained. ``--allow-partial-load`` scores any checkpoint anyway,
logging what did not fit.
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
    parser = argparse.ArgumentParser(description='Test (and evaluate) a LaGS model')
    parser.add_argument('config', help='test config file path')
    parser.add_argument('checkpoint', help='checkpoint file')
    parser.add_argument('--out-metrics', help='also write the metrics as JSON to this file')
    add_common_args(parser)
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    apply_device_args(args)
    if not osp.isfile(args.checkpoint):
        raise SystemExit(f'checkpoint file {args.checkpoint!r} does not exist')
    cfg = load_config(args)
    resolve_work_dir(cfg, args)
    cfg.load_from = args.checkpoint
    if not args.allow_partial_load:
        unexpected = tuple((cfg.get('load_from_partial') or {}).get('allow_unexpected', ()))
        cfg.load_from_partial = dict(allow_missing=(), allow_all=False)
        if unexpected:
            cfg.load_from_partial['allow_unexpected'] = unexpected
    runner = build_runner(cfg)
    with exit_on_user_errors():
        metrics = runner.test()
    if args.out_metrics and runner.rank == 0:
        import json
        import os

        os.makedirs(osp.dirname(osp.abspath(args.out_metrics)), exist_ok=True)
        with open(args.out_metrics, 'w') as f:
            json.dump({k: float(v) for k, v in metrics.items()}, f, indent=2)


if __name__ == '__main__':
    main()
