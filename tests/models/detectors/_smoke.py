"""The detector tests' model and frames: the real smoke configs of ``configs/lags/`` and hand-made
frames packed by the real transforms (``LaGSGridFrame``, ``LaGSPackOccInputs``).

The smoke model is the one `make demo` trains (every stage at small widths, 40 x 40 x 8 grid of
0.4 m voxels, 6 cameras at 64 x 112); the frames are small enough for a unit test but have the
config's geometry, so a config change that breaks the model breaks these tests.
"""

from __future__ import annotations

import math
import os.path as osp

import numpy as np
import torch
from mmdet3d.registry import MODELS
from mmdet3d.structures import LiDARInstance3DBoxes
from mmengine.config import Config
from mmengine.registry import init_default_scope

import lags  # noqa: F401  (registration)
from lags.datasets.transforms import LaGSGridFrame, LaGSPackOccInputs

REPO_ROOT = osp.dirname(osp.dirname(osp.dirname(osp.dirname(osp.abspath(__file__)))))
CONFIGS = osp.join(REPO_ROOT, 'configs', 'lags')
SMOKE_STAGE1 = osp.join(CONFIGS, 'lags-smoke_r18_1xb1-30e_synthetic-stage1.py')
SMOKE_STAGE2 = osp.join(CONFIGS, 'lags-smoke_r18_1xb1-8e_synthetic-stage2.py')

IMG_H, IMG_W, FOCAL, NUM_CAMS = 64, 112, 56.0, 6
CAR_ID, CAR_CLASS, DRIVEABLE, FREE = 7, 4, 11, 17


def smoke_model_cfg(stage: int = 1, **overrides) -> dict:
    """``model`` of a smoke config (stage 1 or 2) as a plain dict, with top-level ``overrides``."""
    cfg = Config.fromfile(SMOKE_STAGE1 if stage == 1 else SMOKE_STAGE2)
    model = cfg.model.to_dict()
    model.update(overrides)
    return model


def build_smoke_model(stage: int = 1, seed: int = 0, **overrides):
    init_default_scope('mmdet3d')  # what the runner does from the config's default_scope
    torch.manual_seed(seed)
    model = MODELS.build(smoke_model_cfg(stage, **overrides))
    model.init_weights()
    return model


def grid_of(model):
    return model.grid


def _camera(yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """cam2img (3, 3) and lidar2cam (4, 4) of a camera at the origin looking along ``yaw``."""
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[s, -c, 0.0], [0.0, 0.0, -1.0], [c, s, 0.0]])  # x right, y down, z forward
    lidar2cam = np.eye(4)
    lidar2cam[:3, :3] = rot
    cam2img = np.array([[FOCAL, 0, IMG_W / 2], [0, FOCAL, IMG_H / 2], [0, 0, 1]])
    return cam2img, lidar2cam


def frame_results(
    model, seed: int, with_object: bool = True, ego_x: float = 0.0, timestamp: float = 0.0, start: bool = True
) -> dict:
    """The pipeline results of one hand-made frame in the LiDAR frame of ``model.grid``.

    A driveable floor, one car (id 7) in front of camera 0, 6 cameras 60 degrees apart, random
    visibility and sparse depth; the ego drives along x (``ego_x`` metres).
    """
    grid = model.grid
    shape = grid.shape
    gen = np.random.default_rng(seed)
    cams = [_camera(k * math.pi / 3) for k in range(NUM_CAMS)]
    cam2img = np.stack([np.pad(c[0], ((0, 1), (0, 1))) + np.diag([0, 0, 0, 1.0]) for c in cams])
    lidar2cam = np.stack([c[1] for c in cams])
    sem = np.full(shape, FREE, dtype=np.int64)
    sem[:, :, 0] = DRIVEABLE
    inst = np.zeros(shape, dtype=np.int64)
    results = dict(
        img=gen.integers(0, 255, (NUM_CAMS, IMG_H, IMG_W, 3), dtype=np.uint8),
        cam2img=cam2img,
        lidar2cam=lidar2cam,
        img_aug_mat=np.tile(np.eye(4), (NUM_CAMS, 1, 1)),
        lidar2img=cam2img @ lidar2cam,
        lidar2ego=np.eye(4),
        ego2global=np.eye(4),
        scene_token='scene-a',
        frame_idx=seed,
        token=f'tok{seed}',
        timestamp=timestamp,
        sequence_start=start,
    )
    results['ego2global'][0, 3] = ego_x
    boxes = np.zeros((0, 9), dtype=np.float32)
    labels = ids = np.zeros(0, dtype=np.int64)
    if with_object:
        cx, cy = shape[0] // 2 + 6, shape[1] // 2  # ~5 m in front of camera 0 (+x)
        lo = (cx - 2, cy - 1, 1)
        hi = (cx + 2, cy + 1, 3)
        sem[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]] = CAR_CLASS
        inst[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]] = CAR_ID
        centre = [grid.min[i] + (lo[i] + hi[i]) / 2 * grid.voxel_size[i] for i in range(3)]
        size = [(hi[i] - lo[i]) * grid.voxel_size[i] for i in range(3)]
        bottom = centre[2] - size[2] / 2
        boxes = np.array([[centre[0], centre[1], bottom, *size, 0.0, 1.0, 0.0]], np.float32)
        labels, ids = np.array([CAR_CLASS]), np.array([CAR_ID])
    results.update(
        gt_pano_sem=sem,
        gt_pano_inst=inst,
        mask_camera=gen.random(shape) > 0.2,
        gt_depth=np.where(gen.random((NUM_CAMS, IMG_H, IMG_W)) > 0.7, 3.0, 0.0).astype(np.float32),
        gt_bboxes_3d=LiDARInstance3DBoxes(torch.from_numpy(boxes), box_dim=9),
        gt_labels_3d=labels,
        gt_instance_ids=ids,
    )
    return results


def pack(results: dict, frame: str = 'lidar'):
    """(images (N, 3, H, W) uint8, data sample): ``LaGSGridFrame`` + ``LaGSPackOccInputs``."""
    packed = LaGSPackOccInputs().transform(LaGSGridFrame(frame).transform(results))
    return packed['inputs']['img'], packed['data_samples']


def batch(model, seeds=(0, 1), with_object: bool = True, training: bool = True) -> dict:
    items = [pack(frame_results(model, s, with_object)) for s in seeds]
    data = dict(inputs=dict(img=[i for i, _ in items]), data_samples=[s for _, s in items])
    return model.data_preprocessor(data, training=training)
