"""TrackOcc's Occ3D-Waymo release -> mmdet3d v2 infos with the tracking keys of docs/data.md.

Input (``<root>`` is mmdet3d's ``kitti_format`` folder)::

    <root>/<split>_infos.pkl     mmdet3d Waymo infos, either 0.x KITTI-style (a list of frames with
                                 ``image``, ``point_cloud``, ``calib``, ``pose``, ``timestamp``,
                                 ``annos``) or their mmdet3d 1.x v2 update (``metainfo`` +
                                 ``data_list`` with ``images``, ``lidar_points``, ``instances``),
                                 as TrackOcc ships them (``waymo_infos_{train,val}_jpg.pkl``)
    <root>/{training,testing}/image_<cam>/<idx:07d>.jpg, .../velodyne/<idx:07d>.bin
    <occ_root>/{training,validation}/<seq:03d>/<frame:03d>_04.npz
                                 semantics, instances, mask_camera, mask_lidar, infov (X, Y, Z)

``sample_idx = prefix * 1000000 + seq * 1000 + frame`` (prefix 0 training, 1 validation, 2
testing). Frames are kept every ``interval``-th Waymo frame (TrackOcc's 5); ``frame_idx`` is
``frame // interval``, so a missing keyframe leaves a gap that clip sampling does not cross.

Output: ``<out_dir>/<prefix>_infos_<split>.pkl`` in the format that
``Occ3DPanopticWaymoDataset`` reads (the same v2 + tracking keys as the nuScenes infos), paths
relative to ``out_dir``; ``occ_path`` points at the release's npz files (nothing is rewritten).

Frames and conventions:

- mmdet3d's Waymo LiDAR points are in the vehicle frame, so ``lidar2ego`` is the identity and
  ``ego2global`` is the info's ``pose``; the Occ3D-Waymo grid is in that frame too.
- Cameras ``image_0..4`` = ``CAM_FRONT``, ``CAM_FRONT_LEFT``, ``CAM_FRONT_RIGHT``,
  ``CAM_SIDE_LEFT``, ``CAM_SIDE_RIGHT``. ``lidar2cam = R0_rect @ Tr_velo_to_cam<i>``; a
  translation column of ``P<i>`` (zero for Waymo) is folded into ``lidar2cam`` so that ``cam2img``
  is a pure 3x3 intrinsic and ``cam2img @ lidar2cam`` equals ``P @ R0_rect @ Tr``.
- Boxes: KITTI-style annotations live in camera-0 coordinates (bottom centre, dims l, h, w,
  ``rotation_y``); mmdet3d's ``CameraInstance3DBoxes.convert_to`` moves them into the LiDAR frame
  with ``correct_yaw=False``, which inverts how mmdet3d's Waymo converter wrote ``rotation_y``
  (``-heading - pi/2``, ignoring the camera's small tilt). ``bbox_3d`` stores the gravity centre.
- Instance ids: the release's voxel ids are the ground truth, so each box takes the voxel id that
  most of its class's voxels inside it carry (one id per box, optimal over the frame with scipy's
  ``linear_sum_assignment``). Boxes with no such voxels keep a track's id where the annotations
  carry a ``track_id`` (an id seen matched in another frame, else a new one per track), otherwise
  a fresh id per box; fresh ids start above every voxel id of the sequence, so an id never names
  both a box and unrelated voxels.
- ``velocity`` (vx, vy) in m/s in the LiDAR frame: central difference of the same id's global
  centre over the neighbouring keyframes (one-sided at a sequence end, 0 when seen once).
"""

from __future__ import annotations

import os
import os.path as osp
import pickle
from collections import Counter, defaultdict
from collections.abc import Sequence

import numpy as np

from ..file_io import load_npz, load_pickle
from ..occ3d_classes import (
    OCC3D_WAYMO_CLASSES,
    OCC3D_WAYMO_PALETTE,
    OCC3D_WAYMO_THING_CLASSES,
    class_metainfo,
)
from .box_assignment import points_in_boxes

#: Camera names in mmdet3d's Waymo order (``image_0`` .. ``image_4``, ``P0`` .. ``P4``).
WAYMO_CAMERAS: tuple[str, ...] = (
    'CAM_FRONT',
    'CAM_FRONT_LEFT',
    'CAM_FRONT_RIGHT',
    'CAM_SIDE_LEFT',
    'CAM_SIDE_RIGHT',
)
#: mmdet3d's Waymo box names (KITTI style) to Occ3D-Waymo thing classes; others (Sign, DontCare)
#: are not tracked and are dropped.
WAYMO_BOX_TO_OCC3D: dict[str, str] = {
    'Car': 'vehicle',
    'Vehicle': 'vehicle',
    'Pedestrian': 'pedestrian',
    'Cyclist': 'cyclist',
}
#: The label order of mmdet3d 1.x's v2 Waymo infos, used when their metainfo has no categories.
MMDET3D_WAYMO_CLASSES: tuple[str, ...] = ('Car', 'Pedestrian', 'Cyclist', 'Sign')
#: ``sample_idx`` prefix -> split folder of ``pano_voxel04`` and of mmdet3d's kitti_format tree.
OCC_SPLIT_DIRS: dict[int, str] = {0: 'training', 1: 'validation', 2: 'testing'}
KITTI_SPLIT_DIRS: dict[int, str] = {0: 'training', 1: 'training', 2: 'testing'}
#: The keys of a TrackOcc ``pano_voxel04`` file.
PANO_KEYS: tuple[str, ...] = ('semantics', 'instances', 'mask_camera', 'mask_lidar', 'infov')
#: Decimal fields of ``sample_idx``: prefix * 1e6 + seq * 1e3 + frame (mmdet3d's Waymo format).
_PREFIX_BASE, _SEQ_BASE = 1_000_000, 1000


def decode_sample_idx(sample_idx: int) -> tuple[int, int, int]:
    """``prefix * 1000000 + seq * 1000 + frame`` -> ``(prefix, seq, frame)``."""
    sample_idx = int(sample_idx)
    if sample_idx < 0:
        raise ValueError(f'sample_idx must be >= 0, got {sample_idx}')
    prefix, rest = divmod(sample_idx, _PREFIX_BASE)
    seq, frame = divmod(rest, _SEQ_BASE)
    return prefix, seq, frame


def _mat(m, shape_ok: Sequence[tuple[int, int]], name: str, where: str) -> np.ndarray:
    m = np.asarray(m, dtype=np.float64)
    if m.shape not in shape_ok:
        raise ValueError(f'{where}: {name} has shape {m.shape}, expected one of {list(shape_ok)}')
    out = np.eye(4)
    out[: m.shape[0], : m.shape[1]] = m
    return out


def waymo_camera_matrices(
    proj: np.ndarray, r0_rect: np.ndarray, tr_velo_to_cam: np.ndarray, where: str = 'calib'
) -> tuple[np.ndarray, np.ndarray]:
    """KITTI-style calibration of one camera -> (``cam2img`` (3, 3), ``lidar2cam`` (4, 4)).

    Args:
        proj: ``P<i>`` (3, 4) or (4, 4) projection of the rectified camera.
        r0_rect: ``R0_rect`` (3, 3) or (4, 4).
        tr_velo_to_cam: ``Tr_velo_to_cam<i>`` (3, 4) or (4, 4), LiDAR -> camera.

    ``P = K [I | K^-1 p]``: the translation ``K^-1 p`` goes into ``lidar2cam`` so that
    ``cam2img @ lidar2cam == P @ R0_rect @ Tr`` with a pure intrinsic ``cam2img``.
    """
    p = _mat(proj, [(3, 4), (4, 4)], 'P', where)
    r0 = _mat(r0_rect, [(3, 3), (4, 4)], 'R0_rect', where)
    tr = _mat(tr_velo_to_cam, [(3, 4), (4, 4)], 'Tr_velo_to_cam', where)
    k = p[:3, :3]
    if abs(np.linalg.det(k)) < 1e-12:
        raise ValueError(f'{where}: the 3x3 block of P is singular: {k.tolist()}')
    shift = np.eye(4)
    shift[:3, 3] = np.linalg.solve(k, p[:3, 3])
    return k.copy(), shift @ r0 @ tr


def camera_boxes_to_lidar(boxes_cam: np.ndarray, lidar2cam: np.ndarray) -> np.ndarray:
    """KITTI camera boxes -> LiDAR boxes with mmdet3d's box structures.

    Args:
        boxes_cam: (M, 7) [x, y, z, l, h, w, rotation_y]: bottom centre in (rectified) camera
            coordinates, metres; dims as mmdet3d's KITTI-style ``dimensions`` (l, h, w).
        lidar2cam: (4, 4) LiDAR -> that camera (``R0_rect @ Tr_velo_to_cam``).

    Returns:
        (M, 7) float64 [x, y, z, l, w, h, yaw] in the LiDAR frame, (x, y, z) the gravity centre,
        yaw in [-pi, pi).
    """
    import torch
    from mmdet3d.structures import Box3DMode, CameraInstance3DBoxes

    boxes_cam = np.asarray(boxes_cam, dtype=np.float64).reshape(-1, 7)
    if len(boxes_cam) == 0:
        return np.zeros((0, 7))
    cam = CameraInstance3DBoxes(torch.from_numpy(boxes_cam))
    lidar = cam.convert_to(Box3DMode.LIDAR, rt_mat=cam.tensor.new_tensor(np.linalg.inv(lidar2cam)))
    out = lidar.tensor.double().numpy().copy()
    out[:, :3] = lidar.gravity_center.double().numpy()
    return out


def match_boxes_to_voxel_ids(
    boxes: np.ndarray,
    labels: np.ndarray,
    semantics: np.ndarray,
    instances: np.ndarray,
    grid_min: Sequence[float],
    voxel_size: Sequence[float],
) -> np.ndarray:
    """The voxel instance id each box covers: (M,) int64, 0 = none.

    A box votes for the ids of the voxels of its own class whose centres lie inside it; boxes and
    ids are then paired one to one maximising the total votes (Hungarian, scipy), pairs without
    votes dropped.

    Args:
        boxes: (M, 7) [x, y, z, l, w, h, yaw] in the grid's frame, (x, y, z) the gravity centre.
        labels: (M,) classes in the class space of ``semantics``.
        semantics, instances: (X, Y, Z) integer arrays, instance 0 = none.
        grid_min, voxel_size: (3,) metres; voxel centres at ``grid_min + (index + 0.5) * size``.
    """
    from scipy.optimize import linear_sum_assignment

    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    labels = np.asarray(labels).reshape(-1)
    out = np.zeros(len(boxes), dtype=np.int64)
    vox = np.nonzero(instances.reshape(-1) > 0)[0]
    if len(boxes) == 0 or vox.size == 0:
        return out
    ijk = np.stack(np.unravel_index(vox, instances.shape), axis=1)
    centres = np.asarray(grid_min, dtype=np.float64) + (ijk + 0.5) * np.asarray(voxel_size, dtype=np.float64)
    vox_sem = semantics.reshape(-1)[vox]
    vox_id = instances.reshape(-1)[vox].astype(np.int64)
    ids, vox_col = np.unique(vox_id, return_inverse=True)
    votes = np.zeros((len(boxes), len(ids)), dtype=np.int64)
    for cls in np.unique(labels):
        rows = np.nonzero(labels == cls)[0]
        sel = np.nonzero(vox_sem == cls)[0]
        if sel.size == 0:
            continue
        inside = points_in_boxes(centres[sel], boxes[rows])  # (n, m)
        for j, row in enumerate(rows):
            votes[row] = np.bincount(vox_col[sel[inside[:, j]]], minlength=len(ids))
    r, c = linear_sum_assignment(votes, maximize=True)
    keep = votes[r, c] > 0
    out[r[keep]] = ids[c[keep]]
    return out


# ---------------------------------------------------------------------------- reading the infos
def _calib_tr(calib: dict, cam: int, where: str) -> np.ndarray:
    names = [f'Tr_velo_to_cam{cam}', f'Tr_velo_to_cam_{cam}'] + (['Tr_velo_to_cam'] if cam == 0 else [])
    for n in names:
        if n in calib:
            return calib[n]
    raise KeyError(f'{where}: calib has none of {names} (has {sorted(calib)})')


def _split_path(path: str, prefix: int, folder: str) -> str:
    """v2 infos keep basenames; mmdet3d puts them under ``<training|testing>/<folder>/``."""
    if osp.dirname(path):
        return path
    return osp.join(KITTI_SPLIT_DIRS.get(prefix, 'training'), folder, path)


def _parse_v1_frame(info: dict, where: str) -> dict:
    """An mmdet3d 0.x KITTI-style Waymo frame -> the converter's frame record."""
    for key in ('image', 'point_cloud', 'calib', 'pose', 'timestamp'):
        if key not in info:
            raise KeyError(f'{where}: frame lacks {key!r} (has {sorted(info)})')
    sample_idx = int(info.get('sample_idx', info['image']['image_idx']))
    where = f'{where} (sample_idx {sample_idx})'
    calib = info['calib']
    img0 = info['image']['image_path']
    if 'image_0' not in img0.split('/'):
        raise ValueError(f'{where}: image_path {img0!r} has no image_0 folder to derive the other cameras')
    cams = []
    for i, name in enumerate(WAYMO_CAMERAS):
        if f'P{i}' not in calib:
            raise KeyError(f'{where}: calib has no P{i} for {name} (has {sorted(calib)})')
        path = '/'.join(f'image_{i}' if part == 'image_0' else part for part in img0.split('/'))
        cams.append((path, calib[f'P{i}'], calib['R0_rect'], _calib_tr(calib, i, where)))
    annos = info.get('annos') or {}
    n = len(annos.get('name', []))
    boxes = np.zeros((n, 7))
    if n:
        boxes[:, :3] = np.asarray(annos['location'], dtype=np.float64).reshape(n, 3)
        boxes[:, 3:6] = np.asarray(annos['dimensions'], dtype=np.float64).reshape(n, 3)
        boxes[:, 6] = np.asarray(annos['rotation_y'], dtype=np.float64).reshape(n)
    return dict(
        sample_idx=sample_idx,
        timestamp=int(info['timestamp']),
        ego2global=_mat(info['pose'], [(4, 4)], 'pose', where),
        lidar_path=info['point_cloud']['velodyne_path'],
        num_pts_feats=int(info['point_cloud'].get('num_features', 6)),
        image_shape=tuple(int(v) for v in info['image']['image_shape'][:2])
        if 'image_shape' in info['image']
        else None,
        cams=cams,
        box_cam=0,
        boxes_cam=boxes,
        names=[str(v) for v in annos.get('name', [])],
        num_pts=list(annos['num_points_in_gt']) if 'num_points_in_gt' in annos else None,
        track_ids=list(annos['track_id']) if 'track_id' in annos else None,
        where=where,
    )


def _parse_v2_frame(info: dict, label_names: dict[int, str], where: str) -> dict:
    """An mmdet3d 1.x v2 Waymo frame (``update_infos_to_v2``) -> the converter's frame record."""
    for key in ('sample_idx', 'images', 'lidar_points', 'ego2global', 'timestamp'):
        if key not in info:
            raise KeyError(f'{where}: frame lacks {key!r} (has {sorted(info)})')
    sample_idx = int(info['sample_idx'])
    prefix = decode_sample_idx(sample_idx)[0]
    where = f'{where} (sample_idx {sample_idx})'
    cams = []
    for i, name in enumerate(WAYMO_CAMERAS):
        img = info['images'].get(name)
        if img is None or 'lidar2cam' not in img or 'cam2img' not in img:
            raise KeyError(f'{where}: images[{name!r}] with cam2img and lidar2cam is missing')
        cams.append(
            (_split_path(img['img_path'], prefix, f'image_{i}'), img['cam2img'], np.eye(3), img['lidar2cam'])
        )
    insts = info.get('instances', info.get('cam_sync_instances', []))
    boxes = np.asarray([inst['bbox_3d'] for inst in insts], dtype=np.float64).reshape(-1, 7)
    front = info['images'][WAYMO_CAMERAS[0]]
    return dict(
        sample_idx=sample_idx,
        timestamp=int(info['timestamp']),
        ego2global=_mat(info['ego2global'], [(4, 4)], 'ego2global', where),
        lidar_path=_split_path(info['lidar_points']['lidar_path'], prefix, 'velodyne'),
        num_pts_feats=int(info['lidar_points'].get('num_pts_feats', 6)),
        image_shape=(int(front['height']), int(front['width'])) if 'height' in front else None,
        cams=cams,
        box_cam=0,
        boxes_cam=boxes,
        names=[label_names.get(int(inst['bbox_label_3d']), 'DontCare') for inst in insts],
        num_pts=[inst['num_lidar_pts'] for inst in insts]
        if all('num_lidar_pts' in i for i in insts)
        else None,
        track_ids=[inst['track_id'] for inst in insts]
        if insts and all('track_id' in i for i in insts)
        else None,
        where=where,
    )


def load_waymo_frames(info_path: str) -> list[dict]:
    """Read an mmdet3d Waymo info pkl (0.x list or v2 dict) into frame records sorted by
    ``sample_idx``."""
    if not osp.isfile(info_path):
        raise FileNotFoundError(f'Waymo info file not found: {info_path}')
    data = load_pickle(info_path, what='Waymo info file')  # names the path if not a pickle / truncated
    if isinstance(data, dict) and 'data_list' in data:
        cats = (data.get('metainfo') or {}).get('categories')
        names = (
            {int(v): k for k, v in cats.items() if int(v) >= 0}
            if cats
            else dict(enumerate(MMDET3D_WAYMO_CLASSES))
        )
        frames = [
            _parse_v2_frame(d, names, f'{info_path}: data_list[{j}]') for j, d in enumerate(data['data_list'])
        ]
    elif isinstance(data, list):
        frames = [_parse_v1_frame(d, f'{info_path}: frame {j}') for j, d in enumerate(data)]
    else:
        raise ValueError(
            f'{info_path}: expected mmdet3d Waymo infos (a list of frames, or a dict with data_list), '
            f'got {type(data).__name__}'
        )
    frames.sort(key=lambda fr: fr['sample_idx'])
    dup = [k for k, c in Counter(fr['sample_idx'] for fr in frames).items() if c > 1]
    if dup:
        raise ValueError(f'{info_path}: sample_idx values {dup[:5]} occur more than once')
    return frames


def load_pano_voxels(path: str, grid_shape: Sequence[int]) -> dict[str, np.ndarray]:
    """Read and check a ``pano_voxel04`` file: every key of ``PANO_KEYS`` with shape ``grid_shape``."""
    if not osp.isfile(path):
        raise FileNotFoundError(f'TrackOcc panoptic labels missing: {path}')
    data = load_npz(path, what='TrackOcc panoptic labels')  # names the path / key if damaged
    missing = [k for k in PANO_KEYS if k not in data]
    if missing:
        raise KeyError(f'{path}: missing keys {missing} (has {sorted(data)})')
    for k in PANO_KEYS:
        if data[k].shape != tuple(grid_shape):
            raise ValueError(f'{path}: {k} has shape {data[k].shape}, expected {tuple(grid_shape)}')
        if not np.issubdtype(data[k].dtype, np.integer) and data[k].dtype != bool:
            raise TypeError(f'{path}: {k} must be integer or bool, got dtype {data[k].dtype}')
    return data


# ---------------------------------------------------------------------------- conversion
def _sequence_ids(frames: list[dict]) -> None:
    """Final ``ids`` per frame from the voxel matches (``matched``) plus track / fresh ids."""
    next_id = max([fr['max_voxel_id'] for fr in frames] + [0]) + 1
    # a track's id: the voxel id it was matched to most often in the sequence
    track_votes: dict = defaultdict(Counter)
    for fr in frames:
        if fr['track_ids'] is not None:
            for t, m in zip(fr['track_ids'], fr['matched']):
                if m > 0:
                    track_votes[t][int(m)] += 1
    track_id = {t: c.most_common(1)[0][0] for t, c in track_votes.items()}
    for fr in frames:
        ids = fr['matched'].copy()
        used = set(ids[ids > 0].tolist())
        for j in np.nonzero(ids == 0)[0]:
            t = fr['track_ids'][j] if fr['track_ids'] is not None else None
            if t is not None and t in track_id and track_id[t] not in used:
                ids[j] = track_id[t]
            else:
                ids[j] = next_id
                next_id += 1
                if t is not None and t not in track_id:
                    track_id[t] = int(ids[j])
            used.add(int(ids[j]))
        fr['ids'] = ids


def _sequence_velocities(frames: list[dict]) -> None:
    """``velos`` (M, 2) per frame, LiDAR frame, m/s, by differences over neighbouring keyframes."""
    centres = []  # id -> global centre per frame
    for fr in frames:
        c = fr['boxes'][:, :3] @ fr['ego2global'][:3, :3].T + fr['ego2global'][:3, 3]
        centres.append(dict(zip(fr['ids'].tolist(), c)))
    for t, fr in enumerate(frames):
        velos = np.zeros((len(fr['ids']), 2))
        for j, iid in enumerate(fr['ids'].tolist()):
            a = t - 1 if t > 0 and frames[t - 1]['frame_idx'] == fr['frame_idx'] - 1 else t
            b = t + 1 if t + 1 < len(frames) and frames[t + 1]['frame_idx'] == fr['frame_idx'] + 1 else t
            if a != t and iid not in centres[a]:
                a = t
            if b != t and iid not in centres[b]:
                b = t
            dt = (frames[b]['timestamp'] - frames[a]['timestamp']) / 1e6
            if a == b or dt <= 0:
                continue
            v_global = (centres[b][iid] - centres[a][iid]) / dt
            velos[j] = (fr['ego2global'][:3, :3].T @ v_global)[:2]
        fr['velos'] = velos


def create_waymo_panoptic_infos(
    root_path: str,
    out_dir: str,
    info_files: dict[str, str],
    occ_root: str | None = None,
    info_prefix: str = 'waymo',
    interval: int = 5,
    grid_shape: Sequence[int] = (200, 200, 16),
    occ_range: Sequence[float] = (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4),
    show_progress: bool = True,
) -> dict[str, str]:
    """Convert TrackOcc's Waymo infos + ``pano_voxel04`` labels; returns {split: info path}.

    Args:
        root_path: mmdet3d's Waymo ``kitti_format`` folder (image / LiDAR paths are relative to it).
        out_dir: where ``<info_prefix>_infos_<split>.pkl`` are written.
        info_files: {split: info pkl path} (relative paths are taken under ``root_path``).
        occ_root: the ``pano_voxel04`` folder (default ``<root_path>/../pano_voxel04``).
        info_prefix: output file name prefix.
        interval: keep Waymo frames whose index is a multiple of it (TrackOcc: 5; 1 keeps all).
        grid_shape, occ_range: the Occ3D-Waymo grid, vehicle (= LiDAR) frame.
        show_progress: mmengine progress bar.
    """
    from mmengine.utils import ProgressBar

    if interval < 1:
        raise ValueError(f'interval must be >= 1, got {interval}')
    occ_root = occ_root or osp.join(osp.dirname(osp.abspath(root_path)), 'pano_voxel04')
    grid_shape = tuple(int(v) for v in grid_shape)
    occ_range = np.asarray(occ_range, dtype=np.float64)
    if occ_range.shape != (6,) or len(grid_shape) != 3:
        raise ValueError(f'occ_range must have 6 values and grid_shape 3, got {occ_range} and {grid_shape}')
    grid_min = occ_range[:3]
    voxel_size = (occ_range[3:] - occ_range[:3]) / np.array(grid_shape)
    meta = class_metainfo(OCC3D_WAYMO_CLASSES, OCC3D_WAYMO_THING_CLASSES, OCC3D_WAYMO_PALETTE)
    meta.update(
        dataset='waymo',
        version='trackocc-waymo',
        info_version='1.1',
        occ_range=occ_range.tolist(),
        voxel_size=voxel_size.tolist(),
        grid_shape=list(grid_shape),
        occ_frame='lidar',
        camera_names=list(WAYMO_CAMERAS),
        frame_interval=interval,
        categories={n: i for i, n in enumerate(OCC3D_WAYMO_CLASSES)},
    )
    os.makedirs(out_dir, exist_ok=True)
    rel = lambda p: osp.relpath(osp.join(root_path, p), out_dir)  # noqa: E731

    paths = {}
    for split, info_file in info_files.items():
        path_in = info_file if osp.isabs(info_file) else osp.join(root_path, info_file)
        frames = [
            fr for fr in load_waymo_frames(path_in) if decode_sample_idx(fr['sample_idx'])[2] % interval == 0
        ]
        sequences: dict[tuple[int, int], list[dict]] = {}
        for fr in frames:
            prefix, seq, frame = decode_sample_idx(fr['sample_idx'])
            if prefix not in OCC_SPLIT_DIRS:
                raise ValueError(
                    f'{fr["where"]}: unknown split prefix {prefix} (known {sorted(OCC_SPLIT_DIRS)})'
                )
            fr['frame_idx'] = frame // interval
            fr['occ_file'] = osp.join(occ_root, OCC_SPLIT_DIRS[prefix], f'{seq:03d}', f'{frame:03d}_04.npz')
            sequences.setdefault((prefix, seq), []).append(fr)
        bar = ProgressBar(len(frames)) if show_progress and frames else None
        data_list = []
        for (prefix, seq), seq_frames in sequences.items():
            scene = f'{OCC_SPLIT_DIRS[prefix]}_{seq:03d}'
            for fr in seq_frames:
                # boxes of thing classes, LiDAR frame; voxel matches from the release's labels
                keep = [j for j, n in enumerate(fr['names']) if n in WAYMO_BOX_TO_OCC3D]
                cam = fr['cams'][fr['box_cam']]
                lidar2cam_rect = _mat(cam[2], [(3, 3), (4, 4)], 'R0_rect', fr['where']) @ _mat(
                    cam[3], [(3, 4), (4, 4)], 'Tr_velo_to_cam', fr['where']
                )
                fr['boxes'] = camera_boxes_to_lidar(fr['boxes_cam'][keep], lidar2cam_rect)
                fr['labels'] = np.array(
                    [OCC3D_WAYMO_CLASSES.index(WAYMO_BOX_TO_OCC3D[fr['names'][j]]) for j in keep],
                    dtype=np.int64,
                )
                fr['num_pts'] = [int(fr['num_pts'][j]) for j in keep] if fr['num_pts'] is not None else None
                fr['track_ids'] = [fr['track_ids'][j] for j in keep] if fr['track_ids'] is not None else None
                occ = load_pano_voxels(fr['occ_file'], grid_shape)
                fr['max_voxel_id'] = int(occ['instances'].max(initial=0))
                fr['matched'] = match_boxes_to_voxel_ids(
                    fr['boxes'], fr['labels'], occ['semantics'], occ['instances'], grid_min, voxel_size
                )
                if bar is not None:
                    bar.update()
            _sequence_ids(seq_frames)
            _sequence_velocities(seq_frames)
            for t, fr in enumerate(seq_frames):
                prev_ok = t > 0 and seq_frames[t - 1]['frame_idx'] == fr['frame_idx'] - 1
                next_ok = t + 1 < len(seq_frames) and seq_frames[t + 1]['frame_idx'] == fr['frame_idx'] + 1
                data_list.append(
                    _frame_info(
                        fr, scene, prev_ok and seq_frames[t - 1], next_ok and seq_frames[t + 1], rel, out_dir
                    )
                )
        path = osp.join(out_dir, f'{info_prefix}_infos_{split}.pkl')
        with open(path, 'wb') as f:
            pickle.dump(dict(metainfo=dict(meta, split=split), data_list=data_list), f)
        paths[split] = path
    return paths


def _token(sample_idx: int) -> str:
    return f'{sample_idx:07d}'


def _frame_info(fr: dict, scene: str, prev, nxt, rel, out_dir: str) -> dict:
    images = {}
    for i, (name, (img_path, proj, r0, tr)) in enumerate(zip(WAYMO_CAMERAS, fr['cams'])):
        cam2img, lidar2cam = waymo_camera_matrices(proj, r0, tr, f'{fr["where"]} {name}')
        images[name] = dict(
            img_path=rel(img_path),
            cam2img=cam2img.tolist(),
            lidar2cam=lidar2cam.tolist(),
            cam2ego=np.linalg.inv(lidar2cam).tolist(),  # lidar2ego is the identity
            timestamp=fr['timestamp'] / 1e6,
        )
        if i == 0 and fr['image_shape'] is not None:
            images[name].update(height=fr['image_shape'][0], width=fr['image_shape'][1])
    instances = []
    for j in range(len(fr['ids'])):
        inst = dict(
            bbox_3d=fr['boxes'][j].tolist(),
            bbox_label=int(fr['labels'][j]),
            bbox_label_3d=int(fr['labels'][j]),
            velocity=fr['velos'][j].tolist(),
            instance_id=int(fr['ids'][j]),
            voxel_matched=bool(fr['matched'][j] > 0),
        )
        if fr['num_pts'] is not None:
            inst['num_lidar_pts'] = fr['num_pts'][j]
            inst['bbox_3d_isvalid'] = fr['num_pts'][j] > 0
        instances.append(inst)
    frame = decode_sample_idx(fr['sample_idx'])[2]
    return dict(
        sample_idx=fr['sample_idx'],
        token=_token(fr['sample_idx']),
        timestamp=fr['timestamp'] / 1e6,
        ego2global=fr['ego2global'].tolist(),
        scene_token=scene,
        scene_name=scene,
        frame_idx=fr['frame_idx'],
        waymo_frame=frame,
        prev=_token(prev['sample_idx']) if prev else '',
        next=_token(nxt['sample_idx']) if nxt else '',
        occ_path=osp.relpath(fr['occ_file'], out_dir),
        lidar_points=dict(
            num_pts_feats=fr['num_pts_feats'], lidar_path=rel(fr['lidar_path']), lidar2ego=np.eye(4).tolist()
        ),
        images=images,
        instances=instances,
    )


__all__ = [
    'WAYMO_CAMERAS',
    'camera_boxes_to_lidar',
    'create_waymo_panoptic_infos',
    'decode_sample_idx',
    'load_pano_voxels',
    'load_waymo_frames',
    'match_boxes_to_voxel_ids',
    'waymo_camera_matrices',
]
