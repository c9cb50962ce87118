"""Rerun recordings (``.rrd``) of LaGS runs: open them with ``rerun FILE.rrd``.

``python tools/visualize_rerun.py CONFIG [CHECKPOINT] --ann-file INFOS --out FILE.rrd [--frames N]
[--data-root DIR] [--device cpu] [--cfg-options ...]`` (also ``tools/infer.py --rerun FILE.rrd``).

One recording per run, timeline ``frame`` (sequence index) and ``time`` (the frames' timestamps).
Entities (the grid frame moves with ``grid2global``, so everything below ``world/grid`` is drawn
where the vehicle was):

- ``world/grid``: the pose of the frame's grid (``Transform3D``);
- ``world/grid/pred/class`` and ``world/grid/pred/track``: the predicted non-free voxel centres
  (``Points3D``), coloured by class (the dataset palette) or by track id (a fixed colour per id, the
  same over time; ``class_ids`` hold the class / the id), switch between them in the viewer;
- ``world/grid/gt/class`` and ``world/grid/gt/track``: the same for the ground truth, when the frame
  names its label file (``occ_path``: frames read from an info file do; online frames have none);
- ``world/grid/gaussians/<stream>``: the Gaussians as ``Ellipsoids3D`` (centres, scales, rotations),
  alpha = opacity, coloured by a 3-component PCA of their features;
- ``world/trajectory``: the ego path so far (``LineStrips3D`` in the global frame);
- ``cameras/<CAM>/image`` with ``cameras/<CAM>/voxels`` (``Points2D``): each image with the predicted
  voxels projected into it, coloured by class.

Needs the ``vis`` extra
(``rerun-sdk``); importing this module without it raises an ImportError that says so.
"""

from __future__ import annotations

import argparse
import os
import os.path as osp
import sys
from collections.abc import Mapping

import numpy as np

sys.path.insert(0, osp.dirname(osp.abspath(__file__)))
from _cli import add_inference_model_args, check_frame_count, exit_on_user_errors, hide_gpus_for_cpu
from render_gaussians import pca_colours

try:
    import rerun as rr
except ImportError as exc:  # pragma: no cover - exercised where the vis extra is absent
    raise ImportError(
        'Rerun recordings need the vis extra: pip install -e .[vis] '
        '(rerun-sdk, pinned in requirements/lock.txt)'
    ) from exc

#: Golden-ratio hue step: consecutive ids get well-separated, fixed colours.
GOLDEN_RATIO_CONJUGATE = 0.618033988749895
#: Saturation / value of track colours (bright, distinct from the dark "free" class).
TRACK_SATURATION, TRACK_VALUE = 0.75, 0.95
#: Point radius of a voxel, as a fraction of the voxel edge.
VOXEL_RADIUS_FRACTION = 0.5
#: 2-D point radius (px) of voxels projected into the images.
IMAGE_POINT_RADIUS_PX = 1.5
#: Cameras' points closer than this (m) are behind or at the lens and not drawn.
MIN_DEPTH_M = 0.1
UINT8_MAX = 255
#: Label of voxels without ground truth in the Occ3D files (never drawn).
GT_IGNORE_LABEL = 255


def track_colours(ids: np.ndarray) -> np.ndarray:
    """(K,) positive track ids -> (K, 3) uint8 RGB, a pure function of the id (stable over time)."""
    ids = np.asarray(ids, dtype=np.int64)
    hue = (ids * GOLDEN_RATIO_CONJUGATE) % 1.0
    h6 = hue * 6.0
    sector = np.floor(h6).astype(int) % 6
    f = h6 - np.floor(h6)
    v, s = TRACK_VALUE, TRACK_SATURATION
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    table = np.stack(
        [
            np.stack([np.full_like(f, v), t, np.full_like(f, p)], 1),
            np.stack([q, np.full_like(f, v), np.full_like(f, p)], 1),
            np.stack([np.full_like(f, p), np.full_like(f, v), t], 1),
            np.stack([np.full_like(f, p), q, np.full_like(f, v)], 1),
            np.stack([t, np.full_like(f, p), np.full_like(f, v)], 1),
            np.stack([np.full_like(f, v), np.full_like(f, p), q], 1),
        ],
        0,
    )
    rgb = table[sector, np.arange(len(ids))]
    return (rgb * UINT8_MAX).round().astype(np.uint8)


def voxel_centres(
    index: np.ndarray, grid_range: tuple[float, ...], voxel_size: tuple[float, ...]
) -> np.ndarray:
    """(P, 3) integer voxel indices -> (P, 3) centres in metres (grid frame)."""
    lo = np.asarray(grid_range[:3], dtype=np.float64)
    return lo + (np.asarray(index, dtype=np.float64) + 0.5) * np.asarray(voxel_size, dtype=np.float64)


def _to_xyzw(wxyz: np.ndarray) -> np.ndarray:
    return np.concatenate([wxyz[:, 1:], wxyz[:, :1]], 1)


class RerunRecorder:
    """Writes a ``.rrd`` of frames run by a :class:`lags.apis.LaGSInferencer`.

    Args:
        path: the ``.rrd`` file (parent folders are created).
        inferencer: gives the grid, the class palette and the free class.
        palette: (K, 3) RGB per class (default: the Occ3D-nuScenes palette).
    """

    def __init__(self, path: str, inferencer, palette: np.ndarray | None = None) -> None:
        from lags.datasets.occ3d_classes import OCC3D_NUSCENES_PALETTE

        os.makedirs(osp.dirname(osp.abspath(path)), exist_ok=True)
        self.path = path
        grid = inferencer.model.grid
        self.grid_range = tuple(float(v) for v in grid.range)
        self.voxel_size = tuple(float(v) for v in grid.voxel_size)
        self.free = int(inferencer.model.panoptic_fusion_head.classes.free)
        self.palette = np.asarray(palette if palette is not None else OCC3D_NUSCENES_PALETTE, dtype=np.uint8)
        self.cams = tuple(inferencer.camera_names)
        self.rec = rr.new_recording(application_id='lags', recording_id=osp.basename(path))
        self.rec.save(path)
        self.trajectory: list[np.ndarray] = []
        self.index = 0

    def log(self, frame: Mapping, result: Mapping) -> None:
        """Logs one frame (the frame given to ``step`` and its result; Gaussians when it has them)."""
        rec = self.rec
        rec.set_time_sequence('frame', self.index)
        rec.set_time_seconds('time', float(result['timestamp']))
        self.index += 1
        pose = np.asarray(result['grid2global'], dtype=np.float64)
        rec.log('world/grid', rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))
        self.trajectory.append(pose[:3, 3].copy())
        rec.log('world/trajectory', rr.LineStrips3D([np.stack(self.trajectory)]))
        centres, classes = self._log_volume('pred', result['pano_sem'], result['pano_inst'])
        if frame.get('occ_path'):
            self._log_gt(str(frame['occ_path']))
        gauss = result.get('gaussians')
        if gauss is not None:
            self._log_gaussians(gauss)
        self._log_cameras(frame, result, centres, classes)

    def _log_volume(self, kind: str, pano_sem, pano_inst) -> tuple[np.ndarray, np.ndarray]:
        """Logs ``world/grid/<kind>/class`` and ``.../track`` of an (X, Y, Z) panoptic volume; returns
        the drawn voxels' centres (P, 3) and classes (P,)."""
        sem, inst = np.asarray(pano_sem), np.asarray(pano_inst)
        index = np.argwhere((sem != self.free) & (sem != GT_IGNORE_LABEL))
        centres = voxel_centres(index, self.grid_range, self.voxel_size)
        classes = sem[tuple(index.T)]
        radius = VOXEL_RADIUS_FRACTION * min(self.voxel_size)
        self.rec.log(
            f'world/grid/{kind}/class',
            rr.Points3D(
                centres, colors=self.palette[classes % len(self.palette)], radii=radius, class_ids=classes
            ),
        )
        ids = inst[tuple(index.T)]
        things = ids > 0
        self.rec.log(
            f'world/grid/{kind}/track',
            rr.Points3D(
                centres[things], colors=track_colours(ids[things]), radii=radius, class_ids=ids[things]
            ),
        )
        return centres, classes

    def _log_gt(self, occ_path: str) -> None:
        """The frame's labels (``semantics`` / ``instances`` (X, Y, Z) of an Occ3D-style .npz)."""
        from lags.datasets.file_io import load_npz

        data = load_npz(occ_path, what='occupancy labels')
        for key in ('semantics', 'instances'):
            if key not in data:
                raise KeyError(f'{occ_path}: no {key!r} to draw the ground truth (has {sorted(data)})')
        self._log_volume('gt', data['semantics'], data['instances'])

    def _log_gaussians(self, gauss: Mapping) -> None:
        colours = (pca_colours(gauss['features']) * UINT8_MAX).round().astype(np.uint8)
        alpha = (np.clip(gauss['opacities'], 0.0, 1.0) * UINT8_MAX).round().astype(np.uint8)
        rgba = np.concatenate([colours, alpha[:, None]], 1)
        start = 0
        for name, size in zip(gauss['stream_names'], gauss['stream_sizes']):
            part = slice(start, start + size)
            start += size
            self.rec.log(
                f'world/grid/gaussians/{name}',
                rr.Ellipsoids3D(
                    centers=gauss['means'][part],
                    half_sizes=gauss['scales'][part],
                    quaternions=_to_xyzw(gauss['rotations'][part]),
                    colors=rgba[part],
                ),
            )

    def _log_cameras(self, frame: Mapping, result: Mapping, centres: np.ndarray, classes: np.ndarray) -> None:
        import mmcv

        lidar2ego = np.asarray(frame['lidar2ego'], dtype=np.float64)
        grid2ego = lidar2ego if result.get('grid_frame') == 'lidar' else np.eye(4)
        for i, cam in enumerate(self.cams):
            image = frame['images'][cam] if isinstance(frame['images'], Mapping) else frame['images'][i]
            bgr = mmcv.imread(image) if isinstance(image, str) else np.asarray(image)
            self.rec.log(f'cameras/{cam}/image', rr.Image(np.ascontiguousarray(bgr[..., ::-1])))
            cam2ego = frame['cam2ego'][cam] if isinstance(frame['cam2ego'], Mapping) else frame['cam2ego'][i]
            k = frame['cam2img'][cam] if isinstance(frame['cam2img'], Mapping) else frame['cam2img'][i]
            grid2cam = np.linalg.inv(np.asarray(cam2ego, dtype=np.float64)) @ grid2ego
            pts = centres @ grid2cam[:3, :3].T + grid2cam[:3, 3]
            front = pts[:, 2] > MIN_DEPTH_M
            uvw = pts[front] @ np.asarray(k, dtype=np.float64)[:3, :3].T
            uv = uvw[:, :2] / uvw[:, 2:3]
            h, w = bgr.shape[:2]
            inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
            cls = classes[front][inside]
            self.rec.log(
                f'cameras/{cam}/voxels',
                rr.Points2D(
                    uv[inside], colors=self.palette[cls % len(self.palette)], radii=IMAGE_POINT_RADIUS_PX
                ),
            )

    def close(self) -> None:
        """Flushes and closes the file."""
        self.rec.flush(blocking=True)
        self.rec.disconnect()


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description='Rerun recording of a LaGS run')
    add_inference_model_args(parser)
    parser.add_argument('--ann-file', required=True, help='mmdet3d v2 info file of the frames')
    parser.add_argument('--out', required=True, help='the .rrd file to write')
    parser.add_argument('--frames', type=int, default=None, help='only the first N frames')
    parser.add_argument(
        '--data-root', help="image paths resolve against it (default: the info file's folder)"
    )
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> str:
    args = parse_args(argv)
    hide_gpus_for_cpu(args.device)
    from lags.apis import LaGSInferencer, info_file_frames

    check_frame_count(args.frames, '--frames')
    frames = info_file_frames(args.ann_file, args.data_root, args.frames)
    with exit_on_user_errors():
        inferencer = LaGSInferencer(
            args.config, args.checkpoint, device=args.device, cfg_options=args.cfg_options
        )
    recorder = RerunRecorder(args.out, inferencer)
    for frame in frames:
        recorder.log(frame, inferencer.step(frame, return_gaussians=True))
    recorder.close()
    print(f'{len(frames)} frames -> {args.out} (open with: rerun {args.out})')
    return args.out


if __name__ == '__main__':
    main()
