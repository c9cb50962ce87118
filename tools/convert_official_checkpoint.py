"""Convert a released LaGS or SGE checkpoint (Lightning ``.ckpt``) into an mmengine checkpoint of this plugin.

    python tools/convert_official_checkpoint.py lags_2s-v99-nusc-f3.ckpt work_dirs/lags_v99_nus_f3.pth \\
        --config configs/lags/lags-2s_v99_8xb1-12e_occ3d-nus-panoptic-stage2.py
    python tools/convert_official_checkpoint.py sge-v99-nusc-f3p5.ckpt work_dirs/sge_v99_nus_f3p5.pth \\
        --config configs/sge/sge_v99_8xb1-12e_occ3d-nus-panoptic-f3p5.py

SGE (the authors' streaming successor, same repository) is detected by its
``ego_motion_compensation.update_gate`` (or its fine-only Gaussian decoders), or named by
``--variant sge``; a LaGS checkpoint given an SGE config, or the reverse, is refused.

The EMA weights (``state_dict``, what the authors evaluate) are converted; ``--raw`` takes the
non-averaged ``current_model_state`` instead. Every official key is mapped (packed q/k/v split, 3-D
kernels moved to our (X, Y, Z) layout) and every floating tensor must be finite (a NaN weight would
make every frame "free"). With ``--config`` the result must load strictly into that config's model;
without it, its keys and shapes must fit the paper config of the detected variant
(``configs/lags/lags-2s_<backbone>_8xb1-12e_occ3d-<nus|waymo>-panoptic-stage<1|2>.py``, built on the
meta device: nothing allocated); where that config is not found, the tool says the result is
unchecked and records ``checked_config=None``. Any refusal (a missing, unexpected or mis-shaped key, a
non-finite tensor, a file that is no Lightning checkpoint, a Waymo checkpoint given a nuScenes config,
an output path that is a folder or under a file) names the keys or path at fault and writes
nothing; the output path is checked before the conversion starts.
The output's ``meta`` names the source file, its SHA-256, the detected variant and which weights
were taken; ``tools/test.py CONFIG OUT.pth`` and ``load_from`` accept it.

The released weights are licensed CC BY-NC-SA 4.0 (non-commercial research use); convert them on your
side, do not redistribute the converted file under other terms.
"""

from __future__ import annotations

import argparse
import os
import os.path as osp
import sys

sys.path.insert(0, osp.dirname(osp.abspath(__file__)))
from mmengine.config import DictAction

#: The paper configs, one per released variant (``backbone``, ``dataset``, ``stage`` of
#: ``lags.release.checkpoint.ReleasedVariant``): what a conversion without --config checks.
PAPER_CONFIG_DIR = osp.join(osp.dirname(osp.dirname(osp.abspath(__file__))), 'configs', 'lags')
PAPER_CONFIG_NAME = 'lags-2s_{backbone}_8xb1-12e_occ3d-{data}-panoptic-stage{stage}.py'
#: SGE's configs (configs/sge), one per released SGE variant (stage f1p7 / f3p5).
SGE_CONFIG_DIR = osp.join(osp.dirname(PAPER_CONFIG_DIR), 'sge')
SGE_CONFIG_NAME = 'sge_{backbone}_8xb1-12e_occ3d-{data}-panoptic-{stage}.py'
DATASET_IN_CONFIG_NAME = {'nuscenes': 'nus', 'waymo': 'waymo'}
STAGE_IN_CONFIG_NAME = {'f1': 1, 'f3': 2}
#: The released methods as the output's licence note names them.
METHOD_NAMES = {'lags': 'LaGS', 'sge': 'SGE'}
#: How many non-finite tensors a refusal names.
MAX_LISTED_TENSORS = 10


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('src', help='released Lightning checkpoint (.ckpt)')
    parser.add_argument('dst', help='output mmengine checkpoint (.pth)')
    parser.add_argument('--config', help="check that the result loads strictly into this config's model")
    parser.add_argument(
        '--raw', action='store_true', help='convert the raw weights (current_model_state), not the EMA ones'
    )
    parser.add_argument(
        '--variant',
        choices=('lags', 'sge'),
        help='the released method (default: detected from the keys; it must agree with them)',
    )
    parser.add_argument('--cfg-options', nargs='+', action=DictAction, metavar='KEY=VALUE')
    return parser.parse_args(argv)


def build_model(config: str, cfg_options: dict | None, device: str = 'cpu'):
    """The config's model on ``device`` (weights not loaded; ``'meta'``: nothing allocated)."""
    import torch
    from mmdet3d.registry import MODELS
    from mmengine.config import Config
    from mmengine.registry import init_default_scope

    import lags  # noqa: F401  (registration)
    from lags.apis.config_checks import ConfigOverrideError, merge_cfg_options

    if not osp.isfile(config):
        raise SystemExit(f'error: config file {config!r} does not exist')
    try:
        cfg = merge_cfg_options(Config.fromfile(config), cfg_options, config)
    except ConfigOverrideError as err:
        raise SystemExit(f'error: {err}') from None
    init_default_scope(cfg.get('default_scope', 'mmdet3d'))
    with torch.device(device):
        return MODELS.build(cfg.model)


def paper_config(variant) -> str:
    """The paper config of a released variant (it may be absent where the tool runs outside the repo)."""
    if variant.family == 'sge':
        name = SGE_CONFIG_NAME.format(
            backbone=variant.backbone, data=DATASET_IN_CONFIG_NAME[variant.dataset], stage=variant.stage
        )
        return osp.join(SGE_CONFIG_DIR, name)
    name = PAPER_CONFIG_NAME.format(
        backbone=variant.backbone,
        data=DATASET_IN_CONFIG_NAME[variant.dataset],
        stage=STAGE_IN_CONFIG_NAME[variant.stage],
    )
    return osp.join(PAPER_CONFIG_DIR, name)


def paper_model(config: str):
    """The model of a paper config for a key / shape check: on the meta device (nothing allocated),
    on the CPU where a module cannot be built there (one that computes a size with ``.item()``)."""
    try:
        return build_model(config, None, device='meta')
    except (RuntimeError, NotImplementedError):
        return build_model(config, None, device='cpu')


def check_finite(state: dict, source: str) -> None:
    """Refuses NaN / inf in any floating tensor of the official state, naming the keys."""
    import torch

    bad = []
    for key, value in state.items():
        if value.is_floating_point() and value.numel() and not bool(torch.isfinite(value).all()):
            nan = int(torch.isnan(value).sum())
            bad.append(
                f'{key} {tuple(value.shape)}: {nan} NaN, {int((~torch.isfinite(value)).sum()) - nan} inf'
            )
    if bad:
        from lags.release import ReleasedKeyError

        listed = '; '.join(bad[:MAX_LISTED_TENSORS]) + (' ...' if len(bad) > MAX_LISTED_TENSORS else '')
        raise ReleasedKeyError(
            f'{source}: {len(bad)} tensor(s) hold NaN or inf, which would propagate into every output '
            f'(e.g. every voxel predicted free): {listed}. Use another checkpoint (--raw takes the '
            'non-averaged weights, if those are finite)'
        )


def check_output_path(dst: str) -> None:
    """Refuses, before any conversion, an output that is a folder or whose parent cannot be made."""
    if osp.isdir(dst):
        raise SystemExit(
            f'error: the output {dst!r} is a folder; give a file path such as {osp.join(dst, "x.pth")!r}'
        )
    parent = osp.dirname(osp.abspath(dst))
    while not osp.exists(parent):
        parent = osp.dirname(parent)
    if not osp.isdir(parent):
        raise SystemExit(f'error: the output {dst!r} cannot be written: {parent!r} is a file, not a folder')
    if not os.access(parent, os.W_OK):
        raise SystemExit(f'error: the output {dst!r} cannot be written: no write permission in {parent!r}')


def convert(args: argparse.Namespace) -> dict:
    """Reads, converts and (with --config) checks; returns the output's meta. Writes only at the end."""
    from lags.release.checkpoint import (
        check_dataset,
        check_family,
        check_fits_model,
        convert_released_state,
        detect_variant,
        read_released_checkpoint,
        save_converted,
        sha256_of,
    )

    state, extras = read_released_checkpoint(args.src, raw=args.raw)
    check_finite(state, args.src)
    family = getattr(args, 'variant', None)
    variant = detect_variant(state, args.src, family)
    checked = args.config
    if args.config:
        model = build_model(args.config, args.cfg_options)
        check_dataset(variant, int(model.encoder.num_classes), args.config)
        check_family(variant, model, args.config)
    converted = convert_released_state(state, args.src, variant.family)
    if args.config:
        check_fits_model(converted, model, args.src)
        model.load_state_dict(converted, strict=True)
    else:
        checked = paper_config(variant)
        if osp.isfile(checked):
            check_fits_model(converted, paper_model(checked), f'{args.src} ({checked})')
        else:
            print(
                f'WARNING: {checked} (the paper config of {variant.name}) is not found: the keys and shapes '
                'are NOT checked against a model; pass --config to check them'
            )
            checked = None
    meta = dict(
        source=osp.abspath(args.src),
        source_sha256=sha256_of(args.src),
        variant=variant.name,
        weights='current_model_state (raw)' if args.raw else 'state_dict (EMA, decay 0.999)',
        official_epoch=extras.get('epoch'),
        official_global_step=extras.get('global_step'),
        checked_config=None if checked is None else osp.abspath(checked),
        licence=f'CC BY-NC-SA 4.0 (the released {METHOD_NAMES[variant.family]} weights): '
        'non-commercial research use',
    )
    save_converted(args.dst, converted, meta)
    return meta


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    if osp.abspath(args.src) == osp.abspath(args.dst):
        raise SystemExit('error: the output would overwrite the source checkpoint')
    check_output_path(args.dst)
    if args.cfg_options and not args.config:
        raise SystemExit(
            'error: --cfg-options change the --config model; without --config they would be ignored'
        )
    from lags.release import ReleasedKeyError

    try:
        meta = convert(args)
    except (ReleasedKeyError, FileNotFoundError) as err:
        raise SystemExit(f'error: {err}') from None
    if args.config:
        checked = f', loads strictly into {args.config}'
    elif meta['checked_config']:
        checked = f', keys and shapes fit the paper config {meta["checked_config"]}'
    else:
        checked = ' (NOT checked against a config)'
    print(f'converted {meta["variant"]} ({meta["weights"]}) -> {args.dst}{checked}')
    return meta


if __name__ == '__main__':
    main()
