"""Convert a released LaGS checkpoint (Lightning ``.ckpt``) into an mmengine checkpoint of this plugin.

    python tools/convert_official_checkpoint.py lags_2s-v99-nusc-f3.ckpt work_dirs/lags_v99_nus_f3.pth \\
        --config configs/lags/lags-2s_v99_8xb1-12e_occ3d-nus-panoptic-stage2.py

The EMA weights (``state_dict``, what the authors evaluate) are converted; ``--raw`` takes the
non-averaged ``current_model_state`` instead. Every official key is mapped (packed q/k/v split, 3-D
kernels moved to our (X, Y, Z) layout); with ``--config`` the result must also load strictly into that
config's model. Any refusal (a missing, unexpected or mis-shaped key, a file that is no Lightning
checkpoint, a Waymo checkpoint given a nuScenes config) names the keys at fault and writes nothing.
The output's ``meta`` names the source file, its SHA-256, the detected variant and which weights
were taken; ``tools/test.py CONFIG OUT.pth`` and ``load_from`` accept it.

The released weights are licensed CC BY-NC-SA 4.0 (non-commercial research use); convert them on your
side, do not redistribute the converted file under other terms.
"""

from __future__ import annotations

import argparse
import os.path as osp
import sys

sys.path.insert(0, osp.dirname(osp.abspath(__file__)))
from mmengine.config import DictAction


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('src', help='released Lightning checkpoint (.ckpt)')
    parser.add_argument('dst', help='output mmengine checkpoint (.pth)')
    parser.add_argument('--config', help="check that the result loads strictly into this config's model")
    parser.add_argument(
        '--raw', action='store_true', help='convert the raw weights (current_model_state), not the EMA ones'
    )
    parser.add_argument('--cfg-options', nargs='+', action=DictAction, metavar='KEY=VALUE')
    return parser.parse_args(argv)


def build_model(config: str, cfg_options: dict | None):
    """The config's model on CPU (weights not loaded)."""
    from mmdet3d.registry import MODELS
    from mmengine.config import Config
    from mmengine.registry import init_default_scope

    import lags  # noqa: F401  (registration)

    if not osp.isfile(config):
        raise SystemExit(f'error: config file {config!r} does not exist')
    cfg = Config.fromfile(config)
    if cfg_options:
        cfg.merge_from_dict(cfg_options)
    init_default_scope(cfg.get('default_scope', 'mmdet3d'))
    return MODELS.build(cfg.model)


def convert(args: argparse.Namespace) -> dict:
    """Reads, converts and (with --config) checks; returns the output's meta. Writes only at the end."""
    from lags.models.official.checkpoint import (
        check_dataset,
        check_fits_model,
        convert_official_state,
        detect_variant,
        read_official_checkpoint,
        save_converted,
        sha256_of,
    )

    state, extras = read_official_checkpoint(args.src, raw=args.raw)
    variant = detect_variant(state, args.src)
    if args.config:
        model = build_model(args.config, args.cfg_options)
        check_dataset(variant, int(model.encoder.num_classes), args.config)
    converted = convert_official_state(state, args.src)
    if args.config:
        check_fits_model(converted, model, args.src)
        model.load_state_dict(converted, strict=True)
    meta = dict(
        source=osp.abspath(args.src),
        source_sha256=sha256_of(args.src),
        variant=variant.name,
        weights='current_model_state (raw)' if args.raw else 'state_dict (EMA, decay 0.999)',
        official_epoch=extras.get('epoch'),
        official_global_step=extras.get('global_step'),
        checked_config=None if args.config is None else osp.abspath(args.config),
        licence='CC BY-NC-SA 4.0 (the released LaGS weights): non-commercial research use',
    )
    save_converted(args.dst, converted, meta)
    return meta


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    if osp.abspath(args.src) == osp.abspath(args.dst):
        raise SystemExit('error: the output would overwrite the source checkpoint')
    from lags.models.official import OfficialKeyError

    try:
        meta = convert(args)
    except (OfficialKeyError, FileNotFoundError) as err:
        raise SystemExit(f'error: {err}') from None
    checked = f', loads strictly into {args.config}' if args.config else ''
    print(f'converted {meta["variant"]} ({meta["weights"]}) -> {args.dst}{checked}')


if __name__ == '__main__':
    main()
