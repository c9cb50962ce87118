"""One online frame: what a robot hands to :meth:`LaGSInferencer.step`, its checks, and its loading.

A frame is a dict (or anything with the same keys)::

    dict(
        images={'CAM_FRONT': HxWx3 uint8 array (BGR, mmcv order) or image path, ...},  # or a list
        cam2img={'CAM_FRONT': (3, 3) intrinsics, pixels, ...},   # or an (N, 3, 3) array
        cam2ego={'CAM_FRONT': (4, 4) camera-to-ego, metres, ...},  # or an (N, 4, 4) array
        lidar2ego=(4, 4) LiDAR-to-ego, metres,
        ego2global=(4, 4) ego-to-global pose, metres,
        timestamp=seconds (float),
        new_sequence=False,            # optional: True starts a new sequence (fresh track ids)
        token='...', scene='...',      # optional names (prediction files, recordings)
        lidar2cam={'CAM_FRONT': (4, 4), ...},  # optional: else inv(cam2ego) @ lidar2ego
    )

Lists / stacked arrays follow the inferencer's camera order (``LaGSInferencer.camera_names``).
:func:`frame_from_info` turns an mmdet3d v2 info entry (``data_list`` item) into such a frame.
"""

from __future__ import annotations

import os.path as osp
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from mmdet3d.registry import TRANSFORMS
from PIL import Image

from ..datasets.transforms.loading_images import LaGSLoadMultiViewImages

#: Rigid-motion tolerance: |R^T R - I| and |det R - 1|. Info files store float32 matrices, whose
#: products are orthonormal to ~1e-6; 1e-3 still refuses any scale or shear a user could mean.
RIGID_TOL = 1e-3
#: Keys a frame must have.
REQUIRED_KEYS = ('images', 'cam2img', 'cam2ego', 'lidar2ego', 'ego2global', 'timestamp')
#: Number of colour channels of a camera image.
IMAGE_CHANNELS = 3
#: A JPEG ends with the end-of-image marker; a file cut short lacks it (decoders such as OpenCV then
#: fill the missing rows grey with only a warning). Entropy-coded data cannot hold the marker bytes
#: (0xFF is stuffed), so its presence near the end is a cheap completeness check.
JPEG_END_MARKER = b'\xff\xd9'
#: Bytes at the end of a JPEG searched for :data:`JPEG_END_MARKER` (encoders may pad after it).
JPEG_TAIL_BYTES = 4096


class FrameError(ValueError):
    """A frame that :meth:`LaGSInferencer.step` refuses; the message names the key and the fault."""


def _per_camera(frame: Mapping, key: str, cams: Sequence[str]) -> list:
    """The per-camera entries of ``frame[key]`` (a dict by name, or a list / array in ``cams`` order)."""
    value = frame[key]
    if isinstance(value, Mapping):
        missing = [c for c in cams if c not in value]
        if missing:
            raise FrameError(
                f'frame[{key!r}] lacks the cameras {missing} (has {sorted(value)}; needs {list(cams)})'
            )
        return [value[c] for c in cams]
    if isinstance(value, (str, bytes)):
        raise FrameError(f'frame[{key!r}] must be one entry per camera {list(cams)}, got a string')
    if len(value) != len(cams):
        raise FrameError(
            f'frame[{key!r}] has {len(value)} entries, the rig has {len(cams)} cameras {list(cams)}'
        )
    return list(value)


def check_rigid(matrix: Any, name: str) -> np.ndarray:
    """A (4, 4) float64 rigid transform (rotation + translation), or :class:`FrameError` naming ``name``."""
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (4, 4):
        raise FrameError(f'{name} must be a (4, 4) matrix, got shape {m.shape}')
    if not np.isfinite(m).all():
        raise FrameError(f'{name} has non-finite entries:\n{m}')
    if np.abs(m[3] - (0.0, 0.0, 0.0, 1.0)).max() > RIGID_TOL:
        raise FrameError(f'{name} is not rigid: its last row is {m[3].tolist()}, not [0, 0, 0, 1]')
    rot = m[:3, :3]
    ortho = np.abs(rot.T @ rot - np.eye(3)).max()
    det = float(np.linalg.det(rot))
    if ortho > RIGID_TOL or abs(det - 1.0) > RIGID_TOL:
        raise FrameError(
            f'{name} is not rigid: its rotation part has |R^T R - I| = {ortho:.3g} and det {det:.4g} '
            f'(tolerance {RIGID_TOL}; a scaled, sheared or mirrored matrix is not a pose)'
        )
    return m


def check_intrinsics(matrix: Any, name: str) -> np.ndarray:
    """(3, 3) float64 pinhole intrinsics with positive focal lengths, or :class:`FrameError`."""
    k = np.asarray(matrix, dtype=np.float64)
    if k.shape == (4, 4):
        k = k[:3, :3]
    if k.shape != (3, 3):
        raise FrameError(f'{name} must be (3, 3) intrinsics, got shape {k.shape}')
    if not np.isfinite(k).all() or k[0, 0] <= 0 or k[1, 1] <= 0 or np.abs(k[2] - (0.0, 0.0, 1.0)).max() > 0:
        raise FrameError(
            f'{name} is not a pinhole matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (fx, fy > 0):\n{k}'
        )
    return k


def _image(value: Any, name: str) -> np.ndarray | str:
    if isinstance(value, str):
        if not osp.isfile(value):
            raise FrameError(f'{name}: image file {value!r} does not exist')
        return value
    img = np.asarray(value)
    if img.ndim != 3 or img.shape[2] != IMAGE_CHANNELS or img.dtype != np.uint8:
        raise FrameError(f'{name} must be an (H, W, 3) uint8 image, got shape {img.shape} dtype {img.dtype}')
    return img


def _image_shape(img: np.ndarray | str, name: str = 'image') -> tuple[int, int]:
    """(H, W) of an image array or file; a file that is no readable image, or a JPEG cut short, is
    a :class:`FrameError` naming it."""
    if isinstance(img, str):
        # The header is enough for the size; the pipeline decodes the pixels once.
        try:
            with Image.open(img) as handle:
                width, height = handle.size
                kind = handle.format
        except Exception as exc:  # PIL raises UnidentifiedImageError, OSError, SyntaxError...
            raise FrameError(
                f'{name}: image file {img!r} cannot be read as an image ({type(exc).__name__}: {exc}); '
                're-export or replace the file'
            ) from exc
        if kind == 'JPEG':
            with open(img, 'rb') as file:
                file.seek(max(0, osp.getsize(img) - JPEG_TAIL_BYTES))
                tail = file.read()
            if JPEG_END_MARKER not in tail:
                raise FrameError(
                    f'{name}: image file {img!r} is a truncated JPEG (no end-of-image marker in its last '
                    f'{JPEG_TAIL_BYTES} bytes; {osp.getsize(img)} bytes in all): re-copy the file'
                )
        return int(height), int(width)
    return int(img.shape[0]), int(img.shape[1])


def sequence_flag(frame: Mapping) -> bool:
    """``frame['new_sequence']`` as a bool (absent or None: False).

    Raises:
        FrameError: any other value than a bool (or numpy bool, 0 / 1): a string such as ``'False'``
            would be true for Python.
    """
    value = frame.get('new_sequence')
    if value is None:
        return False
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)) and int(value) in (0, 1):
        return bool(value)
    raise FrameError(
        f"frame['new_sequence'] must be True or False, got {value!r} ({type(value).__name__}); "
        "a string such as 'False' would count as true"
    )


def validate_frame(
    frame: Mapping, cams: Sequence[str], image_size: tuple[int, int] | None
) -> tuple[dict, tuple[int, int]]:
    """Checks a frame and converts it to the info dict the pipeline reads.

    Args:
        frame: see the module docstring.
        cams: the rig's camera names, in the model's order.
        image_size: the (H, W) pixels every camera image must have (None: any size, equal over cameras).

    Returns:
        (info, (H, W)): ``info`` has ``images`` (name -> ``img_path`` or ``img`` array, ``cam2img``,
        ``lidar2cam``, ``cam2ego``), ``lidar_points['lidar2ego']``, ``ego2global``, ``timestamp``,
        ``token``; all matrices float64.

    Raises:
        FrameError: a missing key or camera, a wrong image size, a non-rigid matrix, a bad timestamp.
    """
    if not isinstance(frame, Mapping):
        raise FrameError(f'a frame is a dict with keys {list(REQUIRED_KEYS)}, got {type(frame).__name__}')
    missing = [k for k in REQUIRED_KEYS if k not in frame]
    if missing:
        raise FrameError(f'frame lacks {missing} (has {sorted(frame)})')
    try:
        timestamp = float(frame['timestamp'])
    except (TypeError, ValueError) as exc:
        raise FrameError(
            f"frame['timestamp'] must be seconds (a number), got {frame['timestamp']!r}"
        ) from exc
    if not np.isfinite(timestamp):
        raise FrameError(f"frame['timestamp'] must be finite, got {timestamp}")
    sequence_flag(frame)
    names = [f'frame[images][{c}]' for c in cams]
    images = [_image(v, n) for n, v in zip(names, _per_camera(frame, 'images', cams))]
    shapes = [_image_shape(img, n) for n, img in zip(names, images)]
    want = tuple(image_size) if image_size is not None else shapes[0]
    for cam, shape in zip(cams, shapes):
        if shape != want:
            why = 'the rig / model size' if image_size is not None else f'camera {cams[0]}'
            raise FrameError(
                f'frame[images][{cam}] is {shape[0]} x {shape[1]} (H x W), {why} is {want[0]} x {want[1]}'
            )
    cam2img = [
        check_intrinsics(k, f'frame[cam2img][{c}]') for c, k in zip(cams, _per_camera(frame, 'cam2img', cams))
    ]
    cam2ego = [
        check_rigid(m, f'frame[cam2ego][{c}]') for c, m in zip(cams, _per_camera(frame, 'cam2ego', cams))
    ]
    lidar2ego = check_rigid(frame['lidar2ego'], 'frame[lidar2ego]')
    ego2global = check_rigid(frame['ego2global'], 'frame[ego2global]')
    if frame.get('lidar2cam') is not None:
        lidar2cam = [
            check_rigid(m, f'frame[lidar2cam][{c}]')
            for c, m in zip(cams, _per_camera(frame, 'lidar2cam', cams))
        ]
    else:
        lidar2cam = [np.linalg.inv(c2e) @ lidar2ego for c2e in cam2ego]
    entries = {}
    for i, cam in enumerate(cams):
        entry = dict(cam2img=cam2img[i], lidar2cam=lidar2cam[i], cam2ego=cam2ego[i])
        entry['img_path' if isinstance(images[i], str) else 'img'] = images[i]
        entries[cam] = entry
    info = dict(
        images=entries,
        lidar_points=dict(lidar2ego=lidar2ego),
        ego2global=ego2global,
        timestamp=timestamp,
        token=str(frame.get('token', f'{timestamp:.6f}')),
        scene_token=str(frame.get('scene', 'online')),
    )
    return info, want


def frame_from_info(info: Mapping, data_root: str = '', new_sequence: bool | None = None) -> dict:
    """An mmdet3d v2 info entry (``data_list`` item, as ``tools/create_data.py`` writes) as a frame.

    Args:
        info: with ``images`` (name -> ``img_path``, ``cam2img``, ``lidar2cam``, ``cam2ego``),
            ``lidar_points['lidar2ego']``, ``ego2global``, ``timestamp`` (s), optional ``token`` /
            ``scene_token`` / ``frame_idx`` / ``occ_path`` (kept as ``frame['occ_path']``, resolved).
        data_root: folder the relative image paths resolve against.
        new_sequence: the frame's flag (None: left to the inferencer's scene / time-gap logic).
    """
    for key in ('images', 'ego2global', 'timestamp'):
        if key not in info:
            raise FrameError(f'info entry {info.get("token", "?")} lacks {key!r} (has {sorted(info)})')
    images = info['images']
    lidar2ego = info.get('lidar_points', {}).get('lidar2ego', np.eye(4))
    frame = dict(
        images={c: osp.join(data_root, v['img_path']) for c, v in images.items()},
        cam2img={c: v['cam2img'] for c, v in images.items()},
        lidar2cam={c: v['lidar2cam'] for c, v in images.items()},
        cam2ego={
            c: v['cam2ego'] if v.get('cam2ego') is not None else lidar2ego @ np.linalg.inv(v['lidar2cam'])
            for c, v in images.items()
        },
        lidar2ego=lidar2ego,
        ego2global=info['ego2global'],
        timestamp=info['timestamp'],
        token=info.get('token', info.get('sample_idx', '?')),
        scene=info.get('scene_token', info.get('scene_name', 'scene')),
    )
    if info.get('occ_path'):  # the labels, for viewers (the inferencer does not read them)
        frame['occ_path'] = osp.join(data_root, info['occ_path'])
    if new_sequence is not None:
        frame['new_sequence'] = bool(new_sequence)
    return frame


@TRANSFORMS.register_module()
class LaGSLoadFrameImages(LaGSLoadMultiViewImages):
    """``LaGSLoadMultiViewImages`` that also takes decoded images (``images[cam]['img']`` arrays).

    Paths are read exactly as by the parent; arrays skip the file read and decode and give the same
    keys (``img`` (N, H, W, 3), ``cam2img`` (N, 4, 4), ``lidar2img``, ``img_aug_mat``...).
    """

    def transform(self, results: dict) -> dict:
        images = results.get('images') or {}
        if not any('img' in images.get(c, {}) for c in self.camera_names):
            return super().transform(results)
        cams = self.camera_names
        imgs = [np.asarray(images[c]['img']) for c in cams]
        lidar2ego = np.asarray(results['lidar_points']['lidar2ego'], dtype=np.float64)
        cam2img = np.tile(np.eye(4), (len(cams), 1, 1))
        for i, c in enumerate(cams):
            cam2img[i, :3, :3] = np.asarray(images[c]['cam2img'], dtype=np.float64)[:3, :3]
        img = np.stack(imgs)
        if self.to_float32:
            img = img.astype(np.float32)
        results['img'] = img
        results['img_path'] = [f'<array {c}>' for c in cams]
        results['cam_names'] = list(cams)
        results['num_views'] = len(cams)
        results['img_shape'] = results['ori_shape'] = results['pad_shape'] = img.shape[1:3]
        results['cam2img'] = cam2img
        results['lidar2cam'] = np.stack([np.asarray(images[c]['lidar2cam'], dtype=np.float64) for c in cams])
        results['cam2ego'] = np.stack([np.asarray(images[c]['cam2ego'], dtype=np.float64) for c in cams])
        results['lidar2ego'] = lidar2ego
        results['ego2global'] = np.asarray(results['ego2global'], dtype=np.float64)
        results['img_aug_mat'] = np.tile(np.eye(4), (len(cams), 1, 1))
        results['lidar2img'] = results['img_aug_mat'] @ results['cam2img'] @ results['lidar2cam']
        return results
