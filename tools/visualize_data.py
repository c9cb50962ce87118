"""Render samples of an info file to PNG: cameras with projected GT boxes, BEVs of the labels.

    python tools/visualize_data.py data/synthetic/synthetic_infos_val.pkl --out-dir vis/ --index 0 5
    python tools/visualize_data.py data/nuscenes/nuscenes_infos_val.pkl --out-dir vis/nuscenes

Reads v2 info files (ours, or mmdet3d's own such as the nuScenes demo keyframe). Paths in the
infos are taken relative to ``--data-root`` (default: the info file's folder). Samples with an
``occ_path`` also get bird's-eye views of the semantics (palette of the info's metainfo) and of the
instance ids (one fixed colour per id, the same as their boxes); samples without one (the demo)
get a note instead. One PNG per sample: ``<out-dir>/<index>_<token>.png``.
"""

from __future__ import annotations

import argparse
import os.path as osp


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('ann_file', help='v2 info pkl (metainfo + data_list)')
    p.add_argument('--out-dir', required=True, help='where the PNG files go')
    p.add_argument(
        '--data-root', default=None, help='folder the info paths are relative to (default: its folder)'
    )
    p.add_argument(
        '--index', type=int, nargs='+', default=None, help='sample indices (default: the first --num)'
    )
    p.add_argument('--num', type=int, default=1, help='number of samples when --index is not given')
    p.add_argument('--cameras', nargs='+', default=None, help='cameras to show (default: all of the sample)')
    p.add_argument('--bev-scale', type=int, default=4, help='BEV pixels per voxel')
    p.add_argument('--mask', default=None, help="restrict the BEVs to a labels.npz mask, e.g. 'mask_camera'")
    p.add_argument('--dpi', type=int, default=100)
    return p.parse_args(argv)


def main(argv=None) -> list[str]:
    args = parse_args(argv)
    import matplotlib

    matplotlib.use('Agg')
    from lags.datasets.file_io import load_pickle
    from lags.datasets.visualization import load_sample, render_sample

    if not osp.isfile(args.ann_file):
        raise SystemExit(f'info file {args.ann_file!r} does not exist')
    data = load_pickle(args.ann_file)  # names the path when it is not a pickle or is truncated
    if not isinstance(data, dict) or 'data_list' not in data:
        raise SystemExit(f'{args.ann_file}: not a v2 info file (a dict with metainfo and data_list)')
    data_list = data['data_list']
    root = args.data_root if args.data_root is not None else osp.dirname(osp.abspath(args.ann_file))
    indices = args.index if args.index is not None else list(range(min(args.num, len(data_list))))
    bad = [i for i in indices if not 0 <= i < len(data_list)]
    if bad:
        raise SystemExit(f'{args.ann_file}: indices {bad} outside [0, {len(data_list)})')
    written = []
    for i in indices:
        info = data_list[i]
        sample = load_sample(info, root, data.get('metainfo', {}), args.cameras)
        token = str(info.get('token', info.get('sample_idx', i)))
        path = osp.join(args.out_dir, f'{i:05d}_{token}.png')
        written.append(render_sample(sample, path, args.bev_scale, args.mask, args.dpi))
        print(path)
    return written


if __name__ == '__main__':
    main()
