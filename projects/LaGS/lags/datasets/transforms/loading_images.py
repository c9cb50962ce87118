"""Multi-view image loading with the camera matrices the LaGS model needs."""

from __future__ import annotations

from collections.abc import Sequence

import mmcv
import numpy as np
from mmcv.transforms import BaseTransform
from mmdet3d.registry import TRANSFORMS

from ..file_io import read_bytes
from .image_aug import resize_antialiased

NUSCENES_CAMERA_NAMES: tuple[str, ...] = (
    'CAM_FRONT',
    'CAM_FRONT_RIGHT',
    'CAM_FRONT_LEFT',
    'CAM_BACK',
    'CAM_BACK_LEFT',
    'CAM_BACK_RIGHT',
)


def _as_4x4(m: np.ndarray, name: str, where: str) -> np.ndarray:
    m = np.asarray(m, dtype=np.float64)
    if m.shape == (3, 3):
        out = np.eye(4)
        out[:3, :3] = m
        return out
    if m.shape == (3, 4):
        out = np.eye(4)
        out[:3] = m
        return out
    if m.shape != (4, 4):
        raise ValueError(f'{where}: {name} must be 3x3, 3x4 or 4x4, got shape {m.shape}')
    return m


@TRANSFORMS.register_module()
class LaGSLoadMultiViewImages(BaseTransform):
    """Load the N camera images of a sample and stack them with their matrices.

    mmdet3d's ``LoadMultiViewImageFromFiles`` returns a list of images and only ``cam2img`` /
    ``lidar2cam``; the LaGS front end needs one (N, H, W, 3) array, ``cam2ego`` for the lifting and
    an image-augmentation matrix that later transforms update, hence this transform.

    Required keys: ``images`` (dict camera name -> ``img_path``, ``cam2img`` (3, 3), ``lidar2cam``
    (4, 4), optional ``cam2ego`` (4, 4)); ``ego2global`` (4, 4); optional
    ``lidar_points['lidar2ego']`` (4, 4).

    Added keys (N cameras in ``camera_names`` order, all matrices float64):

    - ``img``: (N, H, W, 3) uint8 (float32 if ``to_float32``), channels **B, G, R** (mmcv's order,
      the release's ``LoadImages(mode='bgr')``; the data preprocessor does not flip them, so the
      network sees B, G, R, docs/frontend.md);
    - ``img_path``: list of N paths; ``cam_names``: list of N names; ``num_views``: N;
    - ``img_shape``, ``ori_shape``, ``pad_shape``: (H, W);
    - ``cam2img``: (N, 4, 4) intrinsics of the original images;
    - ``lidar2cam``, ``cam2ego``: (N, 4, 4); ``lidar2ego``, ``ego2global``: (4, 4);
    - ``img_aug_mat``: (N, 4, 4) identity (updated by :class:`LaGSImageAug`);
    - ``lidar2img``: (N, 4, 4) = ``img_aug_mat @ cam2img @ lidar2cam``.

    Args:
        camera_names: cameras to load, in this order.
        to_float32: return float32 images.
        color_type: mmcv ``imfrombytes`` flag.
        backend_args: mmengine file backend arguments.
        pad_to_common_size: zero-pad every image at the bottom / right to the largest height and
            width of the rig (Waymo: side cameras 1920 x 886, front ones 1920 x 1280) instead of
            rejecting mixed sizes; intrinsics are unchanged by such padding.
        resize_to: (H, W) pixels every image is resized to first (antialiased bilinear), its
            ``cam2img`` rows 0 and 1 scaled by W' / W and H' / H (the pixel-corner convention): the
            release's Waymo loader stretches the 1920 x 886 side images to 1920 x 1280 this way.
            None: images keep their size.
    """

    def __init__(
        self,
        camera_names: Sequence[str] = NUSCENES_CAMERA_NAMES,
        to_float32: bool = False,
        color_type: str = 'color',
        backend_args: dict | None = None,
        pad_to_common_size: bool = False,
        resize_to: Sequence[int] | None = None,
    ) -> None:
        if len(camera_names) == 0:
            raise ValueError('camera_names is empty')
        if resize_to is not None and (len(resize_to) != 2 or min(int(v) for v in resize_to) < 1):
            raise ValueError(f'resize_to must be (H, W) positive pixels, got {resize_to!r}')
        self.resize_to = None if resize_to is None else (int(resize_to[0]), int(resize_to[1]))
        self.camera_names = tuple(camera_names)
        self.to_float32 = to_float32
        self.color_type = color_type
        self.backend_args = backend_args
        self.pad_to_common_size = pad_to_common_size

    def transform(self, results: dict) -> dict:
        where = f'sample {results.get("token", results.get("sample_idx", "?"))}'
        images = results.get('images')
        if not isinstance(images, dict):
            raise KeyError(f"{where}: results have no 'images' dict")
        missing = [c for c in self.camera_names if c not in images]
        if missing:
            raise KeyError(f'{where}: cameras {missing} are not in images (has {sorted(images)})')
        lidar2ego = _as_4x4(results.get('lidar_points', {}).get('lidar2ego', np.eye(4)), 'lidar2ego', where)
        imgs, paths, cam2img, lidar2cam, cam2ego = [], [], [], [], []
        for cam in self.camera_names:
            info = images[cam]
            path = info['img_path']
            raw = read_bytes(path, self.backend_args, f'{where}: {cam} image')
            try:
                # B, G, R whatever mmcv's global decoding backend (the network's channel order)
                img = mmcv.imfrombytes(raw, flag=self.color_type, channel_order='bgr')
            except Exception as e:  # decoders raise their own types (cv2.error, PIL errors)
                raise OSError(f'{where}: could not decode image {path} ({type(e).__name__}: {e})') from e
            if img is None:
                raise OSError(f'{where}: could not decode image {path} ({len(raw)} bytes)')
            k = _as_4x4(info['cam2img'], f'{cam}.cam2img', where)
            if self.resize_to is not None and img.shape[:2] != self.resize_to:
                scale = np.diag(
                    [self.resize_to[1] / img.shape[1], self.resize_to[0] / img.shape[0], 1.0, 1.0]
                )
                resized = resize_antialiased(img if img.ndim == 3 else img[..., None], self.resize_to)
                img = resized if img.ndim == 3 else resized[..., 0]
                k = scale @ k
            if imgs and img.shape != imgs[0].shape and not self.pad_to_common_size:
                raise ValueError(
                    f'{where}: image {path} has shape {img.shape}, camera 0 has {imgs[0].shape} '
                    '(set pad_to_common_size=True for rigs of mixed sizes, e.g. Waymo)'
                )
            imgs.append(img)
            paths.append(path)
            cam2img.append(k)
            l2c = _as_4x4(info['lidar2cam'], f'{cam}.lidar2cam', where)
            lidar2cam.append(l2c)
            # Waymo-style infos carry no cam2ego: derive it through the LiDAR frame
            c2e = info.get('cam2ego')
            cam2ego.append(
                _as_4x4(c2e, f'{cam}.cam2ego', where) if c2e is not None else lidar2ego @ np.linalg.inv(l2c)
            )
        if self.pad_to_common_size:
            # Zero rows / columns at the bottom and right move no pixel, so cam2img stays valid.
            height, width = max(i.shape[0] for i in imgs), max(i.shape[1] for i in imgs)
            imgs = [
                np.pad(i, ((0, height - i.shape[0]), (0, width - i.shape[1])) + ((0, 0),) * (i.ndim - 2))
                for i in imgs
            ]
        img = np.stack(imgs)
        if self.to_float32:
            img = img.astype(np.float32)
        n = len(imgs)
        results['img'] = img
        results['img_path'] = paths
        results['cam_names'] = list(self.camera_names)
        results['num_views'] = n
        results['img_shape'] = results['ori_shape'] = results['pad_shape'] = img.shape[1:3]
        results['cam2img'] = np.stack(cam2img)
        results['lidar2cam'] = np.stack(lidar2cam)
        results['cam2ego'] = np.stack(cam2ego)
        results['lidar2ego'] = lidar2ego
        results['ego2global'] = _as_4x4(results['ego2global'], 'ego2global', where)
        results['img_aug_mat'] = np.tile(np.eye(4), (n, 1, 1))
        results['lidar2img'] = results['img_aug_mat'] @ results['cam2img'] @ results['lidar2cam']
        return results

    def __repr__(self) -> str:
        return f'{self.__class__.__name__}(camera_names={self.camera_names}, to_float32={self.to_float32})'
