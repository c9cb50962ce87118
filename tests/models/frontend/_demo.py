"""Helpers for the front-end tests: the real nuScenes demo keyframe, independent of lags code.

Everything here is plain numpy (float64) so that the tests compare lags' geometry against a
separate implementation of the same camera model.
"""

from __future__ import annotations

import os.path as osp
import pickle

import numpy as np

from lags.datasets.transforms import NUSCENES_CAMERA_NAMES

DEMO_INFO = 'n015-2018-07-24-11-22-45+0800.pkl'
ORIG_HW = (900, 1600)
# The network's input convention (the release's, docs/frontend.md): channels B, G, R normalised with
# the B, G, R mean / std.
MEAN_BGR = np.array([103.53, 116.28, 123.675])
STD_BGR = np.array([57.375, 57.12, 58.395])


def load_demo(demo_dir: str) -> dict:
    """Calibration of the six cameras, float64: cam2img (6, 3, 3), lidar2cam / cam2ego (6, 4, 4)."""
    with open(osp.join(demo_dir, DEMO_INFO), 'rb') as f:
        info = pickle.load(f)['data_list'][0]
    cams = [info['images'][name] for name in NUSCENES_CAMERA_NAMES]
    return dict(
        cam2img=np.array([c['cam2img'] for c in cams], dtype=np.float64)[:, :3, :3],
        lidar2cam=np.array([c['lidar2cam'] for c in cams], dtype=np.float64),
        cam2ego=np.array([c['cam2ego'] for c in cams], dtype=np.float64),
        lidar2ego=np.array(info['lidar_points']['lidar2ego'], dtype=np.float64),
        img_paths=[osp.join(demo_dir, c['img_path']) for c in cams],
        lidar_path=osp.join(demo_dir, info['lidar_points']['lidar_path']),
    )


def load_lidar_xyz(path: str) -> np.ndarray:
    """(P, 3) float64 LiDAR points (the .pcd.bin holds 5 float32 per point: x, y, z, i, ring)."""
    return np.fromfile(path, dtype=np.float32).reshape(-1, 5)[:, :3].astype(np.float64)


def aug_matrix(scale: float, crop_xy: tuple[float, float], flip_width: float | None = None) -> np.ndarray:
    """4x4 original -> augmented pixels: ``u' = scale * u - x0`` (then ``W' - u'`` if flipped), in the
    pipeline's depth-scaled form (acts on ``[u d, v d, d, 1]``: the translation is in column 2)."""
    mat = np.eye(4)
    mat[0, 0] = mat[1, 1] = scale
    mat[0, 2], mat[1, 2] = -crop_xy[0], -crop_xy[1]
    if flip_width is not None:
        flip = np.eye(4)
        flip[0, 0], flip[0, 2] = -1.0, flip_width
        mat = flip @ mat
    return mat


def back_project(u: float, v: float, depth: float, cam2img: np.ndarray, cam2frame: np.ndarray) -> np.ndarray:
    """3D point (frame metres) of original pixel (u, v) at camera-z ``depth``, by hand."""
    ray = np.linalg.solve(cam2img, np.array([u, v, 1.0]))
    p_cam = np.append(ray * depth, 1.0)
    return (cam2frame @ p_cam)[:3]


def sparse_depth(
    xyz: np.ndarray, lidar2cam: np.ndarray, cam2img: np.ndarray, aug: np.ndarray, out_hw: tuple[int, int]
) -> np.ndarray:
    """(H, W) float32 LiDAR depth map (camera z, metres) in the augmented image, 0 = no return;
    the closest return wins where several hit one pixel."""
    p_cam = (lidar2cam @ np.c_[xyz, np.ones(len(xyz))].T)[:3].T
    p_cam = p_cam[p_cam[:, 2] > 1e-3]
    uvw = (aug[:3, :3] @ cam2img @ p_cam.T).T  # [u' d, v' d, d] (depth-scaled img_aug_mat)
    uv = np.c_[uvw[:, :2] / uvw[:, 2:3], uvw[:, 2]]
    col, row = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    keep = (col >= 0) & (col < out_hw[1]) & (row >= 0) & (row < out_hw[0])
    depth = np.full(out_hw, np.inf)
    np.minimum.at(depth, (row[keep], col[keep]), uv[keep, 2])
    depth[~np.isfinite(depth)] = 0.0
    return depth.astype(np.float32)


def load_images(
    paths: list[str], scale: float, crop_xy: tuple[int, int], out_hw: tuple[int, int]
) -> np.ndarray:
    """(N, 3, H, W) float32 normalised B, G, R: resize by ``scale`` then crop at ``crop_xy``."""
    import cv2

    out = []
    for path in paths:
        img = cv2.imread(path)  # B, G, R, as the network sees them
        img = cv2.resize(img, (round(ORIG_HW[1] * scale), round(ORIG_HW[0] * scale)))
        x0, y0 = crop_xy
        img = img[y0 : y0 + out_hw[0], x0 : x0 + out_hw[1]].astype(np.float64)
        out.append(((img - MEAN_BGR) / STD_BGR).transpose(2, 0, 1))
    return np.stack(out).astype(np.float32)
