"""PFTrackRefinerLoss: hand-computed focal / box / trajectory terms and target selection."""

from __future__ import annotations

import os.path as osp

import numpy as np
import pytest
import torch
from mmdet3d.registry import MODELS
from mmdet3d.structures import Det3DDataSample, LiDARInstance3DBoxes
from mmengine.config import Config
from mmengine.structures import InstanceData

import lags  # noqa: F401  (registration)
from lags.structures import NO_GT, LaGSTrackInstances

K, F = 3, 4
THINGS = (1, 4, 7)  # dataset classes of the K refined logits
TRACKING_CFG = osp.join(
    osp.dirname(osp.dirname(osp.dirname(osp.dirname(osp.abspath(__file__))))),
    'configs',
    '_base_',
    'models',
    'lags_tracking.py',
)


def _loss_fn():
    """The paper's refiner loss (``lags_refiner_loss`` of the tracking config)."""
    cfg = Config.fromfile(TRACKING_CFG).lags_refiner_loss.to_dict()
    return MODELS.build(dict(cfg, thing_classes=THINGS))


def _inputs():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(4, K, generator=g, dtype=torch.float64)
    boxes = (
        torch.tensor([[1.0, 2.0, 0.5, 4.0, 2.0, 1.5, 0.3, 1.0, 0.0]] * 4, dtype=torch.float64)
        + torch.arange(4, dtype=torch.float64)[:, None] * 0.1
    )
    labels = torch.tensor([0, K, 2, K])  # queries 1 and 3 are background
    return logits, boxes, labels


def _focal(logits, labels, alpha=0.25, gamma=2.0):
    target = torch.zeros_like(logits)
    pos = labels < logits.shape[1]
    target[pos, labels[pos]] = 1.0
    p = logits.sigmoid()
    pt = (1 - p) * target + p * (1 - target)
    w = (alpha * target + (1 - alpha) * (1 - target)) * pt.pow(gamma)
    bce = -(target * p.log() + (1 - target) * (1 - p).log())
    return (w * bce).sum()


def test_hand_computed_losses():
    loss_fn = _loss_fn()
    logits, boxes, labels = _inputs()
    gt_boxes = boxes.clone()
    gt_boxes[0, 0] += 0.4  # x off by 0.4 m on positive 0
    gt_boxes[2, 7] += 1.0  # vx off by 1 m/s on positive 2 (velocity code weight 0.2)
    gt_boxes[1] += 50.0  # background rows are ignored
    pred_future = torch.zeros(4, F, 2, dtype=torch.float64)
    gt_future = torch.ones(4, F, 2, dtype=torch.float64)
    valid = torch.ones(4, F, dtype=torch.bool)
    valid[2, 2:] = False  # positive 2 has only two future steps in the GT
    gt_future[3] = 99.0  # background: ignored
    losses = loss_fn.loss_by_targets(logits, boxes, pred_future, labels, gt_boxes, gt_future, valid)
    n_pos = 2.0
    torch.testing.assert_close(losses['loss_refine_cls'], 2.0 * _focal(logits, labels) / n_pos)
    torch.testing.assert_close(
        losses['loss_refine_box'], torch.tensor(0.25 * (0.4 + 0.2 * 1.0) / n_pos, dtype=torch.float64)
    )
    # 4 + 2 valid steps, |0 - 1| in x and y each.
    torch.testing.assert_close(losses['loss_traj'], torch.tensor(0.5 * 2.0, dtype=torch.float64))


def test_no_positives_is_finite_and_differentiable():
    loss_fn = _loss_fn()
    logits, boxes, _ = _inputs()
    logits.requires_grad_(True)
    boxes.requires_grad_(True)
    future = torch.zeros(4, F, 2, dtype=torch.float64, requires_grad=True)
    labels = torch.full((4,), K)
    losses = loss_fn.loss_by_targets(
        logits, boxes, future, labels, boxes.detach(), future.detach(), torch.ones(4, F, dtype=torch.bool)
    )
    assert losses['loss_refine_box'] == 0 and losses['loss_traj'] == 0
    sum(losses.values()).backward()
    assert boxes.grad is not None and future.grad is not None and logits.grad.abs().sum() > 0


def test_bad_targets_raise():
    loss_fn = _loss_fn()
    logits, boxes, labels = _inputs()
    fut = torch.zeros(4, F, 2, dtype=torch.float64)
    ok = torch.ones(4, F, dtype=torch.bool)
    with pytest.raises(ValueError, match='labels must be in'):
        loss_fn.loss_by_targets(logits, boxes, fut, torch.tensor([0, 1, 2, K + 1]), boxes, fut, ok)
    with pytest.raises(ValueError, match='gt_future_valid'):
        loss_fn.loss_by_targets(logits, boxes, fut, labels, boxes, fut, ok.long())
    with pytest.raises(ValueError, match='gt_boxes'):
        loss_fn.loss_by_targets(logits, boxes, fut, labels, boxes[:, :7], fut, ok)


def _sample(ego_x: float, cars: dict[int, float]) -> Det3DDataSample:
    """A frame whose grid frame sits at ``ego_x`` in the world, with cars {id: world x} of class 4."""
    pose = np.eye(4)
    pose[0, 3] = ego_x
    sample = Det3DDataSample(metainfo=dict(grid2global=pose))
    boxes = torch.tensor([[x - ego_x, 2.0, 0.0, 4.0, 2.0, 1.5, 0.0, 0.0, 0.0] for x in cars.values()])
    inst = InstanceData()
    inst.bboxes_3d = LiDARInstance3DBoxes(boxes.reshape(-1, 9), box_dim=9)
    inst.labels_3d = torch.full((len(cars),), 4, dtype=torch.long)
    inst.instance_ids = torch.tensor(list(cars), dtype=torch.long)
    sample.gt_instances_3d = inst
    return sample


def test_targets_follow_the_gt_id_through_the_clip_in_frame_t():
    # The ego drives +0.5 m per frame; car 7 drives +1.5 m per frame in the world, car 3 leaves
    # after frame 1; the queries: 0 -> car 7, 1 -> background, 2 -> car 3.
    clip = [_sample(0.5 * k, {7: 10.0 + 1.5 * k, **({3: -5.0} if k < 2 else {})}) for k in range(3)]
    frame = LaGSTrackInstances.from_detections(
        torch.zeros(3, 8), torch.zeros(3, 3), torch.zeros(3, 9), torch.zeros(3, K), num_future=F
    ).replace(gt_ids=torch.tensor([7, NO_GT, 3]))
    labels, gt_boxes, gt_future, valid = _loss_fn().targets(frame, clip, 0)
    assert labels.tolist() == [THINGS.index(4), K, THINGS.index(4)]
    torch.testing.assert_close(gt_boxes[0, :3], torch.tensor([10.0, 2.0, 0.75]))  # gravity centre
    # Seen from frame 0, car 7 moves +1.5 m per step (world motion, ego motion removed).
    assert valid[0].tolist() == [True, True, False, False]
    torch.testing.assert_close(gt_future[0, :2], torch.tensor([[1.5, 0.0], [1.5, 0.0]]))
    # Car 3 stands still in the world: 0 m in frame 0, and only the step 0 -> 1 exists.
    assert valid[2].tolist() == [True, False, False, False]
    torch.testing.assert_close(gt_future[2, 0], torch.zeros(2))
    assert not valid[1].any()
    # From frame 1 on, the clip has one later frame.
    labels1, _, gt_future1, valid1 = _loss_fn().targets(frame, clip, 1)
    assert valid1[0].tolist() == [True, False, False, False] and not valid1[2].any()
    torch.testing.assert_close(gt_future1[0, 0], torch.tensor([1.5, 0.0]))


def test_targets_need_the_grid_pose():
    frame = LaGSTrackInstances.from_detections(
        torch.zeros(1, 8), torch.zeros(1, 3), torch.zeros(1, 9), torch.zeros(1, K)
    )
    sample = _sample(0.0, {7: 1.0})
    sample.set_metainfo(dict(grid2global=None))
    bare = Det3DDataSample()
    bare.gt_instances_3d = sample.gt_instances_3d
    with pytest.raises(KeyError, match='grid2global.*LaGSGridFrame'):
        _loss_fn().targets(frame, [bare], 0)
