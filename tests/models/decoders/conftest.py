"""Fixtures of the panoptic decoder tests: a tiny camera rig, tiny decoder, GT frames."""

from __future__ import annotations

import os.path as osp

import pytest
import torch
from mmdet3d.structures import Det3DDataSample
from mmengine.config import Config
from mmengine.structures import InstanceData

import lags  # noqa: F401  (registration)
from lags.structures import GridSpec

GRID = (8, 8, 4)
#: The grid of the decoder tests: the paper's range in 8 x 8 x 4 voxels (10 x 10 x 1.6 m).
TEST_GRID = GridSpec((-40.0, -40.0, -1.0, 40.0, 40.0, 5.4), (10.0, 10.0, 1.6))
#: The released box code's range (model.box_range in the paper configs).
BOX_RANGE = (-51.2, -51.2, -1.0, 51.2, 51.2, 5.4)
REPO_ROOT = osp.dirname(osp.dirname(osp.dirname(osp.dirname(osp.abspath(__file__)))))
PAPER_MODEL = osp.join(REPO_ROOT, 'configs', '_base_', 'models', 'lags_v99.py')


def paper_criterion_cfg(**overrides) -> dict:
    """``model.decoder.criterion`` of the paper config (its loss weights and matching costs)."""
    cfg = Config.fromfile(PAPER_MODEL).model.decoder.criterion.to_dict()
    cfg.update(overrides)
    return cfg


def as_sample(gt: dict) -> Det3DDataSample:
    """A GT dict of this file as the data sample ``LaGSPackOccInputs`` would pack."""
    sample = Det3DDataSample()
    for key in ('gt_pano_sem', 'gt_pano_inst', 'mask_camera'):
        if key in gt:
            sample.set_field(gt[key], key)
    inst = InstanceData()
    inst.bboxes_3d = gt['gt_bboxes_3d']
    inst.labels_3d = gt['gt_labels_3d']
    inst.instance_ids = gt['gt_instance_ids']
    sample.gt_instances_3d = inst
    return sample


def make_lidar2img(
    bsz: int, ncam: int, focal: float = 20.0, cx: float = 24.0, cy: float = 16.0
) -> torch.Tensor:
    """Cameras at the origin looking along +x, +y, -x, ... (yaw steps of 90 deg), (B, N, 4, 4)."""
    mats = []
    for n in range(ncam):
        yaw = torch.tensor(n * torch.pi / 2)
        c, s = torch.cos(yaw), torch.sin(yaw)
        rot_z = torch.tensor(
            [[c, s, 0.0, 0.0], [-s, c, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
        )
        # lidar (x fwd, y left, z up) -> camera (x right, y down, z fwd)
        axes = torch.tensor([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]])
        intr = torch.tensor([[focal, 0, cx, 0], [0, focal, cy, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
        mats.append(intr @ axes @ rot_z)
    return torch.stack(mats)[None].expand(bsz, ncam, 4, 4).clone()


def tiny_decoder_cfg(**overrides) -> dict:
    cfg = dict(
        type='TrackOccDecoder',
        num_instance_queries=6,
        num_semantic_queries=4,
        num_layers=2,
        embed_dims=32,
        num_heads=4,
        ffn_dims=64,
        deform_heads=4,
        deform_points=2,
        pos_num_feats=16,
        dropout=0.0,
        perspective_embedding=dict(depth_num=8),
        criterion=paper_criterion_cfg(num_match_points=64),
        grid=TEST_GRID,
        box_range=BOX_RANGE,
    )
    cfg.update(overrides)
    return cfg


def empty_gt(grid=GRID) -> dict:
    """A frame with nothing but free space, all visible."""
    return dict(
        gt_pano_sem=torch.full(grid, 17, dtype=torch.long),
        gt_pano_inst=torch.zeros(grid, dtype=torch.long),
        mask_camera=torch.ones(grid, dtype=torch.bool),
        gt_bboxes_3d=torch.zeros(0, 9),
        gt_labels_3d=torch.zeros(0, dtype=torch.long),
        gt_instance_ids=torch.zeros(0, dtype=torch.long),
    )


def scene_gt(grid=GRID) -> dict:
    """Road (11) floor, vegetation (16) column, two cars (4, ids 3 and 9) and a pedestrian (7, id 5)."""
    sem = torch.full(grid, 17, dtype=torch.long)
    inst = torch.zeros(grid, dtype=torch.long)
    sem[:, :, 0] = 11
    sem[6:, 6:, :] = 16
    sem[1:3, 1:3, 1:3], inst[1:3, 1:3, 1:3] = 4, 3
    sem[4:6, 1:2, 1:2], inst[4:6, 1:2, 1:2] = 4, 9
    sem[1, 5, 1:3], inst[1, 5, 1:3] = 7, 5
    mask = torch.ones(grid, dtype=torch.bool)
    mask[:, :, 3] = False  # top layer invisible
    boxes = torch.tensor(
        [
            [-25.0, -25.0, 1.0, 4.0, 2.0, 1.5, 0.3, 1.0, 0.5],
            [0.0, -30.0, 0.5, 4.5, 1.8, 1.6, -1.2, 0.0, 0.0],
            [-30.0, 15.0, 1.2, 0.6, 0.6, 1.8, 2.0, 0.2, -0.1],
        ]
    )
    return dict(
        gt_pano_sem=sem,
        gt_pano_inst=inst,
        mask_camera=mask,
        gt_bboxes_3d=boxes,
        gt_labels_3d=torch.tensor([4, 4, 7]),
        gt_instance_ids=torch.tensor([3, 9, 5]),
    )


@pytest.fixture
def lidar2img():
    return make_lidar2img


@pytest.fixture
def decoder_cfg():
    return tiny_decoder_cfg


@pytest.fixture
def frames():
    return dict(empty=empty_gt, scene=scene_gt)
