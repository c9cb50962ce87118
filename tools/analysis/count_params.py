"""Print the parameter count of a config's model, in total and per top-level stage.

python tools/analysis/count_params.py CONFIG [--official MANIFEST.json] [--cfg-options k=v ...]

With ``--official``, the counts are printed block by block beside those of a released checkpoint's
manifest (the official key prefixes of each block and where the block sits in our detector, as the
checkpoint converter maps them), and the command exits with status 1 when a block or the total differ.
"""

from __future__ import annotations

import argparse
import json
import math
import os.path as osp
import sys

from mmengine.config import Config, DictAction


def build_model(cfg: Config, device: str = 'meta'):
    """``cfg.model`` built on ``device`` (``'meta'``: the architecture without allocating weights)."""
    import torch
    from mmdet3d.registry import MODELS
    from mmengine.registry import init_default_scope

    import lags  # noqa: F401  (registration)

    init_default_scope(cfg.get('default_scope', 'mmdet3d'))
    with torch.device(device):
        return MODELS.build(cfg.model)


def build_for_counting(cfg: Config):
    """``cfg.model`` on the meta device, on the CPU where a module cannot be built there (one that
    checks a value with ``.item()``), as the checkpoint converter's config check does."""
    try:
        return build_model(cfg)
    except (RuntimeError, NotImplementedError):
        return build_model(cfg, device='cpu')


def count_parameters(cfg: Config) -> dict[str, int]:
    """{stage name: parameter count} of ``cfg.model`` and ``'total'``."""
    model = build_for_counting(cfg)
    counts = {name: sum(p.numel() for p in child.parameters()) for name, child in model.named_children()}
    counts['total'] = sum(p.numel() for p in model.parameters())
    return counts


def compare_with_manifest(cfg: Config, manifest: dict) -> list[dict]:
    """One row per block of :data:`lags.release.checkpoint.PARAMETER_ROWS` (an SGE manifest:
    ``SGE_PARAMETER_ROWS``) and a total: the official key prefixes with their parameter count and our
    module path with its count."""
    from lags.release.checkpoint import REFINER_PREFIX, parameter_rows

    model = build_for_counting(cfg)
    ours = {name: p.numel() for name, p in model.named_parameters()}
    official = {e['name']: math.prod(e['shape']) for e in manifest['entries'] if e['kind'] == 'param'}
    table = parameter_rows(e['name'] for e in manifest['entries'])
    rows = []
    for official_prefixes, ours_prefix in table:
        theirs = sum(n for k, n in official.items() if k.startswith(official_prefixes))
        if theirs == 0 and official_prefixes == (REFINER_PREFIX,):
            theirs = None  # a stage-1 release has no refiner
        mine = sum(n for k, n in ours.items() if k.startswith(ours_prefix))
        rows.append(
            dict(
                official=' + '.join(p.rstrip('.') for p in official_prefixes),
                theirs=theirs,
                ours_path=ours_prefix.rstrip('.'),
                ours=mine,
            )
        )
    covered = tuple(p for prefixes, _ in table for p in prefixes)
    rest = sum(n for k, n in official.items() if not k.startswith(covered))
    if rest:
        rows.append(dict(official='(keys no block owns)', theirs=rest, ours_path='-', ours=0))
    ours_rest = sum(n for k, n in ours.items() if not k.startswith(tuple(o for _, o in table)))
    if ours_rest:
        rows.append(dict(official='-', theirs=0, ours_path='(modules outside the blocks)', ours=ours_rest))
    rows.append(
        dict(official='total', theirs=sum(official.values()), ours_path='total', ours=sum(ours.values()))
    )
    return rows


def _print_rows(rows: list[dict], experiment: str) -> bool:
    width_o = max(max(len(r['official']) for r in rows), len(experiment) + 17)
    width_m = max(len(r['ours_path']) for r in rows)
    title = f'official block ({experiment})'
    print(f'{title:<{width_o}}  {"official":>12}  {"ours":<{width_m}}  {"ours":>12}  match')
    ok = True
    for r in rows:
        theirs = r['theirs']
        if theirs is None:  # a block of our model that this (stage-1) checkpoint does not have
            match = r['ours'] == 0
            theirs_s = '-'
        else:
            match = theirs == r['ours']
            theirs_s = f'{theirs:,}'
        ok &= match
        print(
            f'{r["official"]:<{width_o}}  {theirs_s:>12}  {r["ours_path"]:<{width_m}}  {r["ours"]:>12,}  '
            f'{"yes" if match else "NO"}'
        )
    return ok


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('config')
    parser.add_argument(
        '--official', metavar='MANIFEST', help='a released checkpoint manifest (JSON) to compare with'
    )
    parser.add_argument('--cfg-options', nargs='+', action=DictAction)
    args = parser.parse_args(argv)
    if not osp.isfile(args.config):
        raise SystemExit(f'error: config file {args.config!r} does not exist')
    cfg = Config.fromfile(args.config)
    if args.cfg_options:
        cfg.merge_from_dict(args.cfg_options)
    if args.official:
        if not osp.isfile(args.official):
            raise SystemExit(f'error: manifest {args.official!r} does not exist')
        with open(args.official) as f:
            manifest = json.load(f)
        if 'entries' not in manifest:
            raise SystemExit(f'error: {args.official} has no "entries" list: not a checkpoint manifest')
        ok = _print_rows(
            compare_with_manifest(cfg, manifest), manifest.get('experiment', osp.basename(args.official))
        )
        if not ok:
            sys.exit(1)
        return
    counts = count_parameters(cfg)
    width = max(len(k) for k in counts)
    print(f'{"stage":<{width}}  parameters')
    for name, value in counts.items():
        print(f'{name:<{width}}  {value:>12,}  ({value / 1e6:.2f} M)')


if __name__ == '__main__':
    main()
