"""nuScenes -> mmdet3d v2 infos with tracking keys + Occ3D 4D panoptic labels.

Reads the release with nuscenes-devkit and the Occ3D labels (``<occ3d_root>/<scene>/<token>/
labels.npz``), writes ``<out_dir>/<prefix>_infos_<split>.pkl`` and
``<out_dir>/occ3d_panoptic/<scene>/<token>/labels.npz`` (Occ3D's arrays + ``instances`` int32).

mmdet3d's own converter lives in its non-importable ``.mim/tools`` tree, hard-codes
``./data/nuscenes`` and drops what tracking needs (scene, frame order, instance tokens), so the v2
records are assembled here from the devkit directly, in mmdet3d's conventions: ``bbox_3d`` =
[x, y, z, l, w, h, yaw] in the LiDAR frame with (x, y, z) the box centre, velocities rotated into
the LiDAR frame, ``lidar2cam`` through both sensors' ego poses. Instance ids are the devkit
instance-table index + 1, so they are consistent over time and match the box annotations.

All paths in the infos are relative to ``out_dir`` (the info files' folder).
"""

from __future__ import annotations

import os
import os.path as osp
import pickle
from collections.abc import Sequence

import numpy as np

from ..file_io import load_json, load_npz
from ..occ3d_classes import (
    NUSCENES_CATEGORY_TO_OCC3D,
    OCC3D_NUSCENES_CLASSES,
    OCC3D_NUSCENES_PALETTE,
    OCC3D_NUSCENES_THING_CLASSES,
    class_metainfo,
)
from ..transforms.loading_images import NUSCENES_CAMERA_NAMES
from .box_assignment import assign_instance_ids

#: devkit split names per release version
OFFICIAL_SPLITS = {
    'v1.0-trainval': ('train', 'val'),
    'v1.0-mini': ('mini_train', 'mini_val'),
    'v1.0-test': ('test',),
}


def _transform(rotation_wxyz: Sequence[float], translation: Sequence[float]) -> np.ndarray:
    from pyquaternion import Quaternion

    m = np.eye(4)
    m[:3, :3] = Quaternion(rotation_wxyz).rotation_matrix
    m[:3, 3] = translation
    return m


def load_scene_splits(
    version: str, split_file: str | None, scene_names: Sequence[str]
) -> dict[str, list[str]]:
    """Scene names per split: from ``split_file`` (JSON {split: [names]}), the devkit's official
    lists for known versions, or all scenes as ``train``."""
    if split_file is not None:
        splits = load_json(split_file, what='split file')
        if not isinstance(splits, dict):
            raise ValueError(f'{split_file}: expected a JSON object {{split: [scene names]}}')
        return {k: list(v) for k, v in splits.items()}
    if version in OFFICIAL_SPLITS:
        from nuscenes.utils.splits import create_splits_scenes

        official = create_splits_scenes()
        names = OFFICIAL_SPLITS[version]
        return {n.replace('mini_', ''): official[n] for n in names}
    return {'train': list(scene_names)}


def create_nuscenes_panoptic_infos(
    root_path: str,
    out_dir: str,
    version: str = 'v1.0-trainval',
    occ3d_root: str | None = None,
    info_prefix: str = 'nuscenes',
    split_file: str | None = None,
    occ_frame: str = 'ego',
    grid_shape: Sequence[int] = (200, 200, 16),
    occ_range: Sequence[float] = (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4),
    show_progress: bool = True,
    instance_max_distance: float = 100.0,
) -> dict[str, str]:
    """Convert a nuScenes release (devkit tables) plus Occ3D labels; returns {split: info path}.

    Args:
        root_path: the release root (holding ``<version>/`` and ``samples/``).
        out_dir: where infos and ``occ3d_panoptic/`` are written.
        version: devkit version folder, e.g. ``v1.0-trainval``.
        occ3d_root: folder of Occ3D's ``<scene>/<token>/labels.npz`` (default ``<root>/gts``).
        info_prefix: info file name prefix.
        split_file: optional JSON {split: [scene names]} (needed for non-official versions to
            have more than one split).
        occ_frame: frame of the Occ3D grid, ``'ego'`` (Occ3D-nuScenes) or ``'lidar'``; boxes are
            moved into it for the assignment (infos keep LiDAR-frame boxes).
        grid_shape, occ_range: the Occ3D grid (voxel centres at ``min + (i + 0.5) * size``).
        show_progress: mmengine progress bar.
        instance_max_distance: metres; a thing voxel that overlaps no box of its class takes the
            nearest one only within this distance (the release's 100), else no instance.
    """
    from mmengine.utils import ProgressBar
    from nuscenes.nuscenes import NuScenes
    from pyquaternion import Quaternion

    if occ_frame not in ('ego', 'lidar'):
        raise ValueError(f"occ_frame must be 'ego' or 'lidar', got {occ_frame!r}")
    occ3d_root = occ3d_root or osp.join(root_path, 'gts')
    grid_shape = tuple(int(v) for v in grid_shape)
    occ_range = np.asarray(occ_range, dtype=np.float64)
    grid_min = occ_range[:3]
    voxel_size = (occ_range[3:] - occ_range[:3]) / np.array(grid_shape)
    nusc = NuScenes(version=version, dataroot=root_path, verbose=False)
    splits = load_scene_splits(version, split_file, [s['name'] for s in nusc.scene])
    scene_by_name = {s['name']: s for s in nusc.scene}
    unknown = sorted({n for names in splits.values() for n in names} - set(scene_by_name))
    if unknown:
        raise KeyError(f'scenes {unknown[:5]} of the splits are not in {root_path}/{version}/scene.json')
    thing_ids = [OCC3D_NUSCENES_CLASSES.index(c) for c in OCC3D_NUSCENES_THING_CLASSES]
    meta = class_metainfo(OCC3D_NUSCENES_CLASSES, OCC3D_NUSCENES_THING_CLASSES, OCC3D_NUSCENES_PALETTE)
    meta.update(
        dataset='nuscenes',
        version=version,
        info_version='1.1',
        occ_range=occ_range.tolist(),
        voxel_size=voxel_size.tolist(),
        grid_shape=list(grid_shape),
        occ_frame=occ_frame,
        categories={n: i for i, n in enumerate(OCC3D_NUSCENES_CLASSES)},
    )
    os.makedirs(out_dir, exist_ok=True)
    total = sum(scene_by_name[n]['nbr_samples'] for names in splits.values() for n in names)
    bar = ProgressBar(total) if show_progress and total else None
    cams = [c for c in NUSCENES_CAMERA_NAMES if any(s['channel'] == c for s in nusc.sensor)] or [
        s['channel'] for s in nusc.sensor if s['modality'] == 'camera'
    ]
    rel = lambda p: osp.relpath(osp.join(root_path, p), out_dir)  # noqa: E731

    paths = {}
    for split, names in splits.items():
        data_list = []
        for name in names:
            scene = scene_by_name[name]
            token, frame_idx = scene['first_sample_token'], 0
            while token:
                sample = nusc.get('sample', token)
                lidar_sd = nusc.get('sample_data', sample['data']['LIDAR_TOP'])
                cs = nusc.get('calibrated_sensor', lidar_sd['calibrated_sensor_token'])
                pose = nusc.get('ego_pose', lidar_sd['ego_pose_token'])
                lidar2ego = _transform(cs['rotation'], cs['translation'])
                ego2global = _transform(pose['rotation'], pose['translation'])
                lidar2global = ego2global @ lidar2ego
                images = {}
                for cam in cams:
                    if cam not in sample['data']:
                        continue
                    sd = nusc.get('sample_data', sample['data'][cam])
                    ccs = nusc.get('calibrated_sensor', sd['calibrated_sensor_token'])
                    cpose = nusc.get('ego_pose', sd['ego_pose_token'])
                    cam2ego = _transform(ccs['rotation'], ccs['translation'])
                    cam2global = _transform(cpose['rotation'], cpose['translation']) @ cam2ego
                    images[cam] = dict(
                        img_path=rel(sd['filename']),
                        cam2img=np.asarray(ccs['camera_intrinsic']).tolist(),
                        cam2ego=cam2ego.tolist(),
                        lidar2cam=(np.linalg.inv(cam2global) @ lidar2global).tolist(),
                        sample_data_token=sd['token'],
                        timestamp=sd['timestamp'] / 1e6,
                        height=sd['height'],
                        width=sd['width'],
                    )
                # boxes in the LiDAR frame (devkit Box: centre, wlh, orientation)
                boxes, labels, ids, velos, npts = [], [], [], [], []
                for ann_token in sample['anns']:
                    ann = nusc.get('sample_annotation', ann_token)
                    cls = NUSCENES_CATEGORY_TO_OCC3D.get(ann['category_name'])
                    if cls is None:
                        continue  # not a box class of Occ3D (animal, debris, ...)
                    box = nusc.get_box(ann_token)
                    box.translate(-np.asarray(pose['translation']))
                    box.rotate(Quaternion(pose['rotation']).inverse)
                    box.translate(-np.asarray(cs['translation']))
                    box.rotate(Quaternion(cs['rotation']).inverse)
                    width, length, height = box.wlh
                    boxes.append([*box.center, length, width, height, box.orientation.yaw_pitch_roll[0]])
                    labels.append(OCC3D_NUSCENES_CLASSES.index(cls))
                    ids.append(nusc.getind('instance', ann['instance_token']) + 1)
                    v = np.nan_to_num(nusc.box_velocity(ann_token))
                    v = np.linalg.inv(lidar2global[:3, :3]) @ v
                    velos.append(v[:2].tolist())
                    npts.append(ann['num_lidar_pts'] + ann['num_radar_pts'])
                boxes_l = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
                occ_rel = f'occ3d_panoptic/{name}/{token}/labels.npz'
                src = osp.join(occ3d_root, name, token, 'labels.npz')
                if not osp.exists(src):
                    raise FileNotFoundError(f'Occ3D labels missing for sample {token} of {name}: {src}')
                occ = load_npz(src, what='Occ3D labels')  # names the path / key if damaged
                for k in ('semantics', 'mask_camera', 'mask_lidar'):
                    if k not in occ:
                        raise KeyError(f'{src}: missing key {k!r} (has {sorted(occ)})')
                    if occ[k].shape != grid_shape:
                        raise ValueError(f'{src}: {k} has shape {occ[k].shape}, expected {grid_shape}')
                boxes_occ = boxes_in_frame(boxes_l, lidar2ego) if occ_frame == 'ego' else boxes_l
                # the release's rule (box_assignment.py), with all annotated boxes of the frame
                inst = assign_instance_ids(
                    occ['semantics'],
                    boxes_occ,
                    labels,
                    ids,
                    thing_ids,
                    grid_min,
                    voxel_size,
                    max_distance=instance_max_distance,
                ).astype(np.int32)
                os.makedirs(osp.join(out_dir, osp.dirname(occ_rel)), exist_ok=True)
                np.savez_compressed(osp.join(out_dir, occ_rel), **{**occ, 'instances': inst})
                data_list.append(
                    dict(
                        sample_idx=len(data_list),
                        token=token,
                        timestamp=sample['timestamp'] / 1e6,
                        ego2global=ego2global.tolist(),
                        scene_token=scene['token'],
                        scene_name=name,
                        frame_idx=frame_idx,
                        prev=sample['prev'],
                        next=sample['next'],
                        occ_path=occ_rel,
                        lidar_points=dict(
                            num_pts_feats=5,
                            lidar_path=rel(lidar_sd['filename']),
                            lidar2ego=lidar2ego.tolist(),
                        ),
                        images=images,
                        instances=[
                            dict(
                                bbox_3d=boxes_l[j].tolist(),
                                bbox_label=labels[j],
                                bbox_label_3d=labels[j],
                                velocity=velos[j],
                                instance_id=ids[j],
                                num_lidar_pts=npts[j],
                                bbox_3d_isvalid=npts[j] > 0,
                            )
                            for j in range(len(boxes))
                        ],
                    )
                )
                token, frame_idx = sample['next'], frame_idx + 1
                if bar is not None:
                    bar.update()
        path = osp.join(out_dir, f'{info_prefix}_infos_{split}.pkl')
        with open(path, 'wb') as f:
            pickle.dump(dict(metainfo=dict(meta, split=split), data_list=data_list), f)
        paths[split] = path
    return paths


def boxes_in_frame(boxes: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """Move (M, 7) [x, y, z, l, w, h, yaw] boxes by a rigid ``transform`` (4, 4) whose rotation is
    about z up to roll/pitch noise (as LiDAR-to-ego is); the yaw gains the transform's yaw."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7).copy()
    boxes[:, :3] = boxes[:, :3] @ transform[:3, :3].T + transform[:3, 3]
    boxes[:, 6] += np.arctan2(transform[1, 0], transform[0, 0])
    return boxes


__all__ = ['boxes_in_frame', 'create_nuscenes_panoptic_infos', 'load_scene_splits']
