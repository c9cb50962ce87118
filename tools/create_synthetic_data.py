"""Write the synthetic world (lags.datasets.synthetic) in the nuScenes / Occ3D layout.

Example (the CPU benchmark's world, `make data`)::

    python tools/create_synthetic_data.py --out data/synthetic --scenes 16 --frames 8 --val-scenes 4 \
        --seed 0 --grid 40 40 8 --range -8 -8 -1 8 8 2.2 --image-size 64 112 --pedestrian-gap 8 20
"""

from __future__ import annotations

import argparse
import time

from lags.datasets.synthetic import CameraRig, LidarSpec, SyntheticWorldConfig, write_synthetic_dataset


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--out', required=True, help='output folder (the dataset root)')
    p.add_argument('--scenes', type=int, default=4)
    p.add_argument('--frames', type=int, default=8, help='frames per scene')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--val-scenes', type=int, default=1, help='the last N scenes form the val split')
    p.add_argument('--grid', type=int, nargs=3, default=(200, 200, 16), metavar=('X', 'Y', 'Z'))
    p.add_argument(
        '--range',
        type=float,
        nargs=6,
        default=(-40.0, -40.0, -1.0, 40.0, 40.0, 5.4),
        metavar='M',
        help='x_min y_min z_min x_max y_max z_max in metres (LiDAR frame)',
    )
    p.add_argument('--cams', type=int, default=6, help='number of cameras (6: the nuScenes rig)')
    p.add_argument('--image-size', type=int, nargs=2, default=(256, 448), metavar=('H', 'W'))
    p.add_argument('--lidar-beams', type=int, default=32)
    p.add_argument('--lidar-azimuths', type=int, default=1024)
    p.add_argument('--version', default='v1.0-synthetic', help='devkit table folder name')
    p.add_argument(
        '--pedestrian-gap',
        type=float,
        nargs=2,
        default=None,
        metavar=('MIN', 'MAX'),
        help='spacing of pedestrians / cyclists along the sidewalks, metres (default: the world config)',
    )
    p.add_argument(
        '--vehicle-gap',
        type=float,
        nargs=2,
        default=None,
        metavar=('MIN', 'MAX'),
        help='spacing of vehicles, m',
    )
    return p.parse_args(argv)


def main(argv=None) -> None:
    from mmengine.utils import ProgressBar

    args = parse_args(argv)
    density = {}
    if args.pedestrian_gap is not None:
        density['pedestrian_gap_range'] = tuple(args.pedestrian_gap)
    if args.vehicle_gap is not None:
        density['vehicle_gap_range'] = tuple(args.vehicle_gap)
    cfg = SyntheticWorldConfig(grid_shape=tuple(args.grid), occ_range=tuple(args.range), **density)
    rig = CameraRig.evenly_spaced(args.cams, image_size=tuple(args.image_size))
    lidar = LidarSpec(num_beams=args.lidar_beams, num_azimuths=args.lidar_azimuths)
    bar = ProgressBar(args.scenes * args.frames)
    start = time.time()
    out = write_synthetic_dataset(
        args.out,
        args.scenes,
        args.frames,
        args.seed,
        cfg,
        rig,
        lidar,
        num_val_scenes=args.val_scenes,
        version=args.version,
        progress=lambda done, total: bar.update(),
    )
    print(
        f'\nwrote {out["num_samples"]} samples to {args.out} in {time.time() - start:.1f} s: '
        f'{out["info_files"]}'
    )


if __name__ == '__main__':
    main()
