"""Image augmentation for multi-view frames with exact matrix bookkeeping.

Every camera image goes through resize -> crop -> horizontal flip -> rotation about the output
centre. The composition is one affine map ``A`` of pixel coordinates (pixel centres at integer
coordinates, the convention of OpenCV's warps), applied to the image with a resize plus one
``cv2.warpAffine``; the same ``A`` is written into the 4x4 ``img_aug_mat`` so that a 3D point
projected with the updated ``lidar2img`` lands exactly where its pixel moved.

``img_aug_mat`` acts on depth-scaled homogeneous pixels: ``[u' d, v' d, d, 1]^T = img_aug_mat @
[u d, v d, d, 1]^T`` with d the camera depth, so ``lidar2img = img_aug_mat @ cam2img @ lidar2cam``
and lifting undoes the augmentation with ``inv(img_aug_mat)``.

Two crop geometries are available:

- ``'resize_crop'`` (default): scale the whole image by the drawn factor, then cut ``final_size``
  from it (bottom crop fraction ``crop_bottom_range``, random / centred horizontal offset);
- ``'crop_resize'``: the released LaGS transform (its ``RandomScaleAndCropImages`` for training and
  ``ScaleAndCropImages`` for testing): cut a box of ``final_size / scale`` source pixels (zero
  filled where it leaves the image), its top at ``h_offset`` of the spare height (1.0: the box
  keeps the bottom rows), its left edge uniformly random (training) or centred (test), and resize
  the box to ``final_size``. The test scale is the largest box of the output aspect ratio that
  fits the image: 1600 x 900 -> 800 x 320 keeps the bottom 640 rows.

``intrinsics_convention='corner'`` writes the same pixel map in the coordinates the release uses
(pixel (0, 0) spans [0, 1) x [0, 1), i.e. ``x = u + 0.5``), in which a resize by s is ``x' = s x``
and a flip is ``x' = W - x``: the matrix then equals the release's intrinsics update ``K' = M K``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from mmcv.transforms import BaseTransform
from mmdet3d.registry import TRANSFORMS

#: results key holding a per-clip seed (set by the dataset with ``clip_shared_aug``): frames that
#: carry the same seed get the same augmentation draws.
AUG_SEED_KEY = 'aug_seed'

#: the draws that ``share_across_cameras`` can share: scale and crop offsets, flip, rotation.
SHAREABLE_DRAWS: tuple[str, ...] = ('crop', 'flip', 'rotate')
GEOMETRIES: tuple[str, ...] = ('resize_crop', 'crop_resize')
INTRINSICS_CONVENTIONS: tuple[str, ...] = ('centre', 'corner')


def affine_to_aug_mat(a: np.ndarray) -> np.ndarray:
    """Embed a (2, 3) pixel affine map into the (4, 4) depth-scaled ``img_aug_mat`` form."""
    m = np.eye(4)
    m[:2, :3] = a
    return m


def _translation(dx: float, dy: float) -> np.ndarray:
    return np.array([[1.0, 0.0, dx], [0.0, 1.0, dy], [0.0, 0.0, 1.0]])


def centre_to_corner(a: np.ndarray) -> np.ndarray:
    """Rewrite a (3, 3) pixel map from pixel-centre coordinates ``u`` to corner ones ``x = u + 0.5``."""
    return _translation(0.5, 0.5) @ a @ _translation(-0.5, -0.5)


def crop_with_zero_fill(img: np.ndarray, top: int, left: int, height: int, width: int) -> np.ndarray:
    """Rows [top, top + height) and columns [left, left + width) of an (H, W, ...) image; the part of
    the box outside the image is zero (as torchvision's ``crop`` pads)."""
    h, w = img.shape[:2]
    out = np.zeros((height, width) + img.shape[2:], dtype=img.dtype)
    r0, r1 = max(top, 0), min(top + height, h)
    c0, c1 = max(left, 0), min(left + width, w)
    if r1 > r0 and c1 > c0:
        out[r0 - top : r1 - top, c0 - left : c1 - left] = img[r0:r1, c0:c1]
    return out


def resize_antialiased(img: np.ndarray, size: tuple[int, int], mode: str = 'bilinear') -> np.ndarray:
    """Resize an (H, W, C) image to ``size`` = (H', W') with torch's antialiased interpolation
    (``align_corners=False``; torchvision's tensor ``resize(antialias=True)``). Integer images are
    rounded and clipped back to their dtype; float64 images are resized in float64, others in float32."""
    work = torch.float64 if img.dtype == np.float64 else torch.float32
    x = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)[None].to(work)
    if mode == 'nearest':
        y = F.interpolate(x, size=size, mode='nearest')  # torchvision's NEAREST, like cv2's
    else:
        y = F.interpolate(x, size=size, mode=mode, align_corners=False, antialias=True)
    y = y[0].permute(1, 2, 0).numpy()
    if np.issubdtype(img.dtype, np.integer):
        info = np.iinfo(img.dtype)
        y = np.clip(np.round(y), info.min, info.max)
    return y.astype(img.dtype)


class _Draws:
    """Uniform / Bernoulli / integer draws from numpy's global RNG (``seed=None``) or a seeded one."""

    def __init__(self, seed: int | None = None) -> None:
        self.rng = None if seed is None else np.random.default_rng(int(seed))

    def uniform(self, lo: float, hi: float) -> float:
        if self.rng is None:
            # numpy's global RNG on purpose: mmengine seeds it per dataloader worker
            return float(np.random.uniform(lo, hi))  # noqa: NPY002
        return float(self.rng.uniform(lo, hi))

    def chance(self, p: float) -> bool:
        if self.rng is None:
            return bool(np.random.rand() < p)  # noqa: NPY002
        return bool(self.rng.random() < p)

    def integer(self, lo: int, hi: int) -> int:
        """An integer in [lo, hi], both included."""
        if self.rng is None:
            return int(np.random.randint(lo, hi + 1))  # noqa: NPY002
        return int(self.rng.integers(lo, hi + 1))


@TRANSFORMS.register_module()
class LaGSImageAug(BaseTransform):
    """Resize / crop / flip / rotate every camera image and update ``img_aug_mat`` and ``lidar2img``.

    Required keys: ``img`` (N, H, W, 3), ``cam2img``, ``lidar2cam``, ``img_aug_mat`` (N, 4, 4)
    (from :class:`LaGSLoadMultiViewImages`). Optional: ``aug_seed`` (int, see ``seed_key``).
    Modified keys: ``img`` (N, H', W', 3) with (H', W') = ``final_size``, ``img_shape``,
    ``pad_shape``, ``img_aug_mat`` (left-multiplied by this transform's map), ``lidar2img``.
    Added keys: ``img_aug_params``: per camera dict(resized, crop, flip, rotate) for
    ``'resize_crop'``, dict(box=(top, left, height, width) in source pixels, scale, flip, rotate)
    for ``'crop_resize'``.

    Training samples a scale in ``resize_range``, the crop placement, a flip with ``flip_prob``
    and a rotation (degrees) in ``rotate_range``, independently per camera unless named in
    ``share_across_cameras``. ``test_mode=True`` is deterministic: no flip, no rotation, the test
    scale and a horizontally centred crop at the bottom (``'resize_crop'``) or at
    ``test_h_offset`` (``'crop_resize'``).

    Args:
        final_size: (H', W') output size; the paper's nuScenes input is (320, 800).
        resize_range: scale range for training (output pixels per source pixel).
        crop_bottom_range: ``'resize_crop'``: fraction of the resized height cut from the bottom.
        flip_prob: probability of a horizontal flip.
        rotate_range: rotation range in degrees (counter-clockwise in the image).
        test_mode: deterministic test-time resize and crop.
        test_scale: ``'resize_crop'`` test-time scale (None: ``W' / W``).
        interpolation: interpolation name, 'linear' or 'nearest'.
        geometry: ``'resize_crop'`` or ``'crop_resize'`` (the release's, see the module docstring).
        h_offset_range: ``'crop_resize'`` training: range of the box top as a fraction of the
            spare height ``H - box height`` (1.0: bottom-aligned, the release's (1.0, 1.0)).
        test_h_offset: ``'crop_resize'`` test: the same fraction (the release's 1.0).
        share_across_cameras: draws made once per sample and shared by all cameras, a subset of
            ('crop', 'flip', 'rotate'); the release shares ('crop', 'flip') and rotates each
            camera on its own.
        antialias: resize with torch's antialiased interpolation (the release's torchvision
            ``resized_crop(antialias=True)``) instead of ``cv2.resize``.
        intrinsics_convention: ``'centre'`` (pixel centres at integer coordinates) or
            ``'corner'`` (the release's: ``x = u + 0.5``) for the matrix written to
            ``img_aug_mat``; the image warp is the same.
        seed_key: results key of a seed that, when present, replaces numpy's global RNG for
            this sample's draws (one augmentation per stage-2 clip); None ignores it.
    """

    def __init__(
        self,
        final_size: tuple[int, int] = (320, 800),
        resize_range: tuple[float, float] = (0.47, 0.625),
        crop_bottom_range: tuple[float, float] = (0.0, 0.0),
        flip_prob: float = 0.5,
        rotate_range: tuple[float, float] = (-5.4, 5.4),
        test_mode: bool = False,
        test_scale: float | None = None,
        interpolation: str = 'linear',
        geometry: str = 'resize_crop',
        h_offset_range: tuple[float, float] = (1.0, 1.0),
        test_h_offset: float = 1.0,
        share_across_cameras: Sequence[str] = (),
        antialias: bool = False,
        intrinsics_convention: str = 'centre',
        seed_key: str | None = AUG_SEED_KEY,
    ) -> None:
        if len(final_size) != 2 or min(final_size) < 1:
            raise ValueError(f'final_size must be (H, W) positive, got {final_size}')
        if not 0 < resize_range[0] <= resize_range[1]:
            raise ValueError(f'resize_range must be 0 < lo <= hi, got {resize_range}')
        if not 0.0 <= flip_prob <= 1.0:
            raise ValueError(f'flip_prob must be in [0, 1], got {flip_prob}')
        flags = {'linear': cv2.INTER_LINEAR, 'nearest': cv2.INTER_NEAREST}
        if interpolation not in flags:
            raise ValueError(f'interpolation must be one of {sorted(flags)}, got {interpolation!r}')
        if geometry not in GEOMETRIES:
            raise ValueError(f'geometry must be one of {GEOMETRIES}, got {geometry!r}')
        if not 0.0 <= h_offset_range[0] <= h_offset_range[1] <= 1.0:
            raise ValueError(f'h_offset_range must be 0 <= lo <= hi <= 1, got {h_offset_range}')
        if not 0.0 <= test_h_offset <= 1.0:
            raise ValueError(f'test_h_offset must be in [0, 1], got {test_h_offset}')
        unknown = sorted(set(share_across_cameras) - set(SHAREABLE_DRAWS))
        if unknown:
            raise ValueError(
                f'share_across_cameras names unknown draws {unknown}; choose from {SHAREABLE_DRAWS}'
            )
        if intrinsics_convention not in INTRINSICS_CONVENTIONS:
            raise ValueError(
                f'intrinsics_convention must be one of {INTRINSICS_CONVENTIONS}, '
                f'got {intrinsics_convention!r}'
            )
        if test_scale is not None and geometry == 'crop_resize':
            raise ValueError("test_scale applies to geometry='resize_crop'; 'crop_resize' fits the image")
        self.final_size = tuple(int(v) for v in final_size)
        self.resize_range = resize_range
        self.crop_bottom_range = crop_bottom_range
        self.flip_prob = flip_prob
        self.rotate_range = rotate_range
        self.test_mode = test_mode
        self.test_scale = test_scale
        self.interpolation = interpolation
        self.interp = flags[interpolation]
        self.geometry = geometry
        self.h_offset_range = h_offset_range
        self.test_h_offset = test_h_offset
        self.share_across_cameras = tuple(share_across_cameras)
        self.antialias = antialias
        self.intrinsics_convention = intrinsics_convention
        self.seed_key = seed_key

    # ------------------------------------------------------------------ draws
    def sample_params(self, height: int, width: int, draws: _Draws | None = None) -> dict:
        """Draw (or, in test mode, fix) one camera's augmentation for an (height, width) image."""
        draws = draws if draws is not None else _Draws()
        if self.geometry == 'crop_resize':
            return self._sample_crop_resize(height, width, draws)
        fh, fw = self.final_size
        if self.test_mode:
            scale = self.test_scale if self.test_scale is not None else fw / width
            bottom, flip, rot = 0.0, False, 0.0
        else:
            scale = draws.uniform(*self.resize_range)
            bottom = draws.uniform(*self.crop_bottom_range)
            flip = draws.chance(self.flip_prob)
            rot = draws.uniform(*self.rotate_range)
        nh, nw = max(1, int(round(height * scale))), max(1, int(round(width * scale)))
        y0 = int(round(nh * (1.0 - bottom))) - fh
        if self.test_mode:
            x0 = (nw - fw) // 2
        else:
            x0 = draws.integer(0, max(0, nw - fw)) if nw >= fw else (nw - fw) // 2
        return dict(resized=(nh, nw), crop=(x0, y0), flip=flip, rotate=rot)

    def _sample_crop_resize(self, height: int, width: int, draws: _Draws) -> dict:
        fh, fw = self.final_size
        if self.test_mode:
            # the largest box of the output's aspect ratio that fits the image
            fit = min(height / fh, width / fw)
            bh, bw = int(round(fh * fit)), int(round(fw * fit))
            top = int(round(max(height - bh, 0) * self.test_h_offset))
            left = max(width - bw, 0) // 2
            return dict(box=(top, left, bh, bw), scale=1.0 / fit, flip=False, rotate=0.0)
        scale = draws.uniform(*self.resize_range)
        bh, bw = int(round(fh / scale)), int(round(fw / scale))
        spare = max(height - bh, 0)
        top = draws.integer(
            int(round(self.h_offset_range[0] * spare)), int(round(self.h_offset_range[1] * spare))
        )
        left = draws.integer(0, max(width - bw, 0))
        flip = draws.chance(self.flip_prob)
        rot = draws.uniform(*self.rotate_range)
        return dict(box=(top, left, bh, bw), scale=scale, flip=flip, rotate=rot)

    def _draw_all(self, n: int, height: int, width: int, results: dict) -> list[dict]:
        """One parameter dict per camera, the ``share_across_cameras`` draws taken from camera 0."""
        seed = results.get(self.seed_key) if self.seed_key is not None else None
        draws = _Draws(seed)
        # without a seed the call keeps its historical two-argument form
        params = [
            self.sample_params(height, width) if seed is None else self.sample_params(height, width, draws)
            for _ in range(n)
        ]
        shared_keys = []
        for name in self.share_across_cameras:
            shared_keys += {
                'crop': ('resized', 'crop', 'box', 'scale'),
                'flip': ('flip',),
                'rotate': ('rotate',),
            }[name]
        for p in params[1:]:
            for k in shared_keys:
                if k in params[0]:
                    p[k] = params[0][k]
        return params

    # ------------------------------------------------------------------ geometry
    def _resize_map(self, params: dict, height: int, width: int) -> np.ndarray:
        """(3, 3) pixel-centre map of the resize (and, for 'crop_resize', the crop before it)."""
        if self.geometry == 'crop_resize':
            fh, fw = self.final_size
            top, left, bh, bw = params['box']
            sx, sy = fw / bw, fh / bh
            # resized pixel centres: u' + 0.5 = s (u - left + 0.5)
            return np.array(
                [[sx, 0.0, sx * (0.5 - left) - 0.5], [0.0, sy, sy * (0.5 - top) - 0.5], [0, 0, 1.0]]
            )
        nh, nw = params['resized']
        sx, sy = nw / width, nh / height
        # cv2.resize maps pixel centres as u' + 0.5 = s (u + 0.5)
        return np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])

    def affine(self, params: dict, height: int, width: int) -> np.ndarray:
        """(3, 3) homogeneous pixel map of ``params`` (original pixel -> augmented pixel), pixel
        centres at integer coordinates."""
        fh, fw = self.final_size
        a = self._resize_map(params, height, width)
        if self.geometry == 'resize_crop':
            x0, y0 = params['crop']
            a = _translation(-x0, -y0) @ a
        if params['flip']:
            a = np.array([[-1.0, 0, fw - 1], [0, 1.0, 0], [0, 0, 1.0]]) @ a
        if params['rotate']:
            # counter-clockwise on screen (image y points down) about the output centre
            r = math.radians(params['rotate'])
            c, s = math.cos(r), math.sin(r)
            cx, cy = (fw - 1) / 2, (fh - 1) / 2
            rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
            a = _translation(cx, cy) @ rot @ _translation(-cx, -cy) @ a
        return a

    def _resize(self, img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        """Resize an (H, W, C) image to ``size`` = (H', W')."""
        if self.antialias:
            return resize_antialiased(img, size, 'nearest' if self.interpolation == 'nearest' else 'bilinear')
        return cv2.resize(img, (size[1], size[0]), interpolation=self.interp).reshape(size + img.shape[2:])

    def transform(self, results: dict) -> dict:
        img = results['img']
        n, h, w = img.shape[:3]
        fh, fw = self.final_size
        out = np.empty((n, fh, fw, img.shape[3]), dtype=img.dtype)
        aug = np.empty((n, 4, 4))
        all_params = self._draw_all(n, h, w, results)
        for i, p in enumerate(all_params):
            a = self.affine(p, h, w)
            if self.geometry == 'crop_resize':
                resized = self._resize(crop_with_zero_fill(img[i], *p['box']), (fh, fw))
            else:
                resized = self._resize(img[i], p['resized'])
            # the rest of the map (crop, flip, rotation) after the resize
            rest = a @ np.linalg.inv(self._resize_map(p, h, w))
            if self.geometry == 'crop_resize' and np.allclose(rest, np.eye(3), rtol=0.0, atol=1e-12):
                out[i] = resized
            else:
                out[i] = cv2.warpAffine(
                    resized,
                    rest[:2],
                    (fw, fh),
                    flags=self.interp,
                    borderMode=cv2.BORDER_CONSTANT,
                    borderValue=0,
                ).reshape(fh, fw, -1)
            if self.intrinsics_convention == 'corner':
                a = centre_to_corner(a)
            aug[i] = affine_to_aug_mat(a[:2])
        results['img'] = out
        results['img_shape'] = results['pad_shape'] = (fh, fw)
        results['img_aug_mat'] = aug @ results['img_aug_mat']
        results['lidar2img'] = results['img_aug_mat'] @ results['cam2img'] @ results['lidar2cam']
        results['img_aug_params'] = all_params
        return results

    def __repr__(self) -> str:
        return (
            f'{self.__class__.__name__}(final_size={self.final_size}, resize_range={self.resize_range}, '
            f'flip_prob={self.flip_prob}, rotate_range={self.rotate_range}, test_mode={self.test_mode}, '
            f'geometry={self.geometry!r}, share_across_cameras={self.share_across_cameras}, '
            f'antialias={self.antialias}, intrinsics_convention={self.intrinsics_convention!r})'
        )
