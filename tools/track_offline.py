"""Re-associates stored per-frame panoptic predictions of any system with a baseline tracker, e.g.

    python tools/track_offline.py lca work_dirs/preds work_dirs/preds_lca --layout ours \\
        --ann-file data/synthetic/synthetic_infos_val.pkl
    python tools/eval_predictions.py work_dirs/preds_lca --layout ours --ann-file ...

METHOD is one of ``perframe``, ``minvis``, ``ctvis``, ``lca``, ``ab3dmot`` (the associators of
``lags.models.trackers.associators``, docs/baselines.md). Frames are visited scene by scene in
``frame_idx`` order from the info file; each frame's pose is ``ego2global`` (times
``lidar_points.lidar2ego`` when the grid is in the LiDAR frame). Every prediction file
``<PRED_DIR>/<scene>/<token>.npz`` is read in ``--layout`` and written to the same path under
OUT_DIR in the same layout, with ``pano_inst`` replaced by the track ids (voxels without an
instance keep their value). ``minvis`` / ``ctvis`` need per-instance embeddings in the files:
``obj_idxes`` (K,) instance ids and ``obj_embeddings`` (K, C), as the authors' release writes.
The grid comes from the info file's metainfo (``occ_range``, ``voxel_size``, ``occ_frame``) or the
flags.
"""

from __future__ import annotations

import argparse
import ast
import itertools
import os.path as osp
import sys
from collections.abc import Sequence
from pathlib import Path

import mmengine
import numpy as np
from mmdet3d.registry import MODELS

sys.path.insert(0, osp.dirname(osp.abspath(__file__)))
from eval_predictions import checked_infos

from lags.evaluation.functional import load_prediction, prediction_path
from lags.evaluation.functional.prediction_io import LAYOUTS, from_official_ids, save_prediction
from lags.models.trackers.associators import ASSOCIATORS, instances_from_panoptic, relabel
from lags.structures import GridSpec

#: Keys of the per-instance embeddings in a prediction file (the authors' release).
OBJ_IDS_KEY = 'obj_idxes'
OBJ_EMBED_KEY = 'obj_embeddings'
#: Methods that compare embeddings.
EMBEDDING_METHODS = ('minvis', 'ctvis')
#: Track ids are relabelled in this type: a file's own type (uint8, int16...) could wrap new ids.
ID_DTYPE = np.int64


def narrowest_lossless(ids: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """``ids`` (int64) in the input file's ``dtype`` when every id fits it, else left int64."""
    info = np.iinfo(dtype)
    if ids.size == 0 or (int(ids.min()) >= info.min and int(ids.max()) <= info.max):
        return ids.astype(dtype)
    return ids


def frame_pose(info: dict, frame: str) -> np.ndarray:
    """(4, 4) grid-frame-to-global pose of one info (``ego2global`` [@ ``lidar2ego``])."""
    if 'ego2global' not in info:
        raise KeyError(f'info {info.get("token")} lacks ego2global (needed for ego-motion compensation)')
    pose = np.asarray(info['ego2global'], np.float64)
    if frame == 'lidar':
        lidar2ego = (info.get('lidar_points') or {}).get('lidar2ego')
        if lidar2ego is None:
            raise KeyError(f'info {info.get("token")} lacks lidar_points.lidar2ego (grid frame lidar)')
        pose = pose @ np.asarray(lidar2ego, np.float64)
    return pose


def load_embeddings(path: Path, layout: str = 'ours') -> dict[int, np.ndarray] | None:
    """Instance id -> embedding from a prediction file's ``obj_idxes`` / ``obj_embeddings``, or None.

    The ids are returned in memory's convention (0 = none, ids from 1), the one ``load_prediction``
    gives the volume: the release's ``obj_idxes`` (ids from 0, ``layout='official'``) are shifted by
    one like its ``pano_inst``, so each embedding stays keyed by the id its voxels carry.
    """
    with np.load(path, allow_pickle=False) as data:
        if OBJ_IDS_KEY not in data.files or OBJ_EMBED_KEY not in data.files:
            return None
        ids, embeds = data[OBJ_IDS_KEY].reshape(-1), data[OBJ_EMBED_KEY]
    if embeds.ndim != 2 or len(embeds) != len(ids):
        raise ValueError(f'{path}: {OBJ_EMBED_KEY} {embeds.shape} must be ({len(ids)}, C) for {OBJ_IDS_KEY}')
    if layout == 'official':
        ids = from_official_ids(ids)
    return {int(i): e for i, e in zip(ids, embeds)}


def build_grid(metainfo: dict, args: argparse.Namespace) -> dict:
    rng = args.grid_range or metainfo.get('occ_range')
    size = args.voxel_size or metainfo.get('voxel_size')
    frame = args.frame or metainfo.get('occ_frame')
    if rng is None or size is None or frame is None:
        raise KeyError(
            f'{args.ann_file}: metainfo lacks occ_range / voxel_size / occ_frame; pass --grid-range, '
            '--voxel-size and --frame'
        )
    return dict(range=list(rng), voxel_size=list(size), frame=frame)


def track(
    method: str,
    pred_dir: str | Path,
    out_dir: str | Path,
    ann_file: str | Path,
    *,
    layout: str,
    scene_key: str = 'scene_token',
    tracker_cfg: dict | None = None,
    args: argparse.Namespace | None = None,
) -> int:
    """Re-associates every frame of ``ann_file``; returns the number of files written."""
    if method not in ASSOCIATORS:
        raise ValueError(f'METHOD must be one of {sorted(ASSOCIATORS)}, got {method!r}')
    infos = checked_infos(ann_file, scene_key)
    data = mmengine.load(str(ann_file))  # readable: load_infos read it
    metainfo = data.get('metainfo', {}) if isinstance(data, dict) else {}
    args = args or argparse.Namespace(grid_range=None, voxel_size=None, frame=None, ann_file=ann_file)
    grid = build_grid(metainfo, args)
    grid_shape = GridSpec.coerce(grid).shape
    cfg = dict(type=ASSOCIATORS[method], grid=grid, **(tracker_cfg or {}))
    associator = MODELS.build(cfg)
    infos = sorted(infos, key=lambda i: (str(i[scene_key]), int(i['frame_idx'])))
    written = 0
    for _, scene in itertools.groupby(infos, key=lambda i: str(i[scene_key])):
        for index, info in enumerate(scene):
            src = prediction_path(pred_dir, info[scene_key], info['token'])
            # the reader refuses a wrong grid shape (file, layout, both shapes) and negative ids
            sem, inst = load_prediction(src, grid_shape, layout=layout)
            embeddings = load_embeddings(src, layout)
            if method in EMBEDDING_METHODS and embeddings is None:
                raise KeyError(f'{src} has no {OBJ_IDS_KEY} / {OBJ_EMBED_KEY}: {method} needs embeddings')
            frame, values = instances_from_panoptic(
                sem,
                inst,
                frame_pose(info, grid['frame']),
                index == 0,
                embeddings=embeddings if method in EMBEDDING_METHODS else None,
            )
            ids = associator.associate(frame)
            # 0 = no instance in memory; save_prediction writes the release's -1 for 'official'.
            # Relabelled in int64: new ids in the file's own type (uint8...) would wrap and collide.
            out = relabel(inst.astype(ID_DTYPE), values, ids.astype(ID_DTYPE), none_value=0)
            out = narrowest_lossless(out, inst.dtype)
            save_prediction(prediction_path(out_dir, info[scene_key], info['token']), sem, out, layout=layout)
            written += 1
    return written


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument('method', choices=sorted(ASSOCIATORS))
    parser.add_argument('pred_dir', help='folder with <scene>/<token>.npz per-frame predictions')
    parser.add_argument('out_dir', help='where the re-associated files go (same layout)')
    parser.add_argument('--ann-file', required=True, help='mmdet3d v2 info file: scenes, frame order, poses')
    parser.add_argument(
        '--layout',
        choices=LAYOUTS,
        default='ours',
        help="stored axis order: 'ours' [X, Y, Z] or 'official' [Z, Y, X]",
    )
    parser.add_argument('--scene-key', default='scene_token', help='info key naming the <scene> folder')
    parser.add_argument(
        '--grid-range', type=float, nargs=6, default=None, help='grid range (m), default metainfo occ_range'
    )
    parser.add_argument(
        '--voxel-size', type=float, nargs=3, default=None, help='voxel size (m), default metainfo voxel_size'
    )
    parser.add_argument(
        '--frame', choices=('lidar', 'ego'), default=None, help='grid frame, default metainfo occ_frame'
    )
    parser.add_argument(
        '--cfg', default='{}', help='tracker arguments as a Python dict literal, e.g. "{\'iou_thr\': 0.2}"'
    )
    args = parser.parse_args(argv)

    written = track(
        args.method,
        args.pred_dir,
        args.out_dir,
        args.ann_file,
        layout=args.layout,
        scene_key=args.scene_key,
        tracker_cfg=ast.literal_eval(args.cfg),
        args=args,
    )
    print(f'{args.method}: re-associated {written} frames into {args.out_dir}')
    return written


if __name__ == '__main__':
    try:
        main()
    except (OSError, ValueError) as error:  # PredictionFileError is a ValueError
        raise SystemExit(f'error: {error}') from None
    except KeyError as error:  # str(KeyError) would quote the message
        raise SystemExit(f'error: {error.args[0]}') from None
