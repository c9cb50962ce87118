"""LaGSVoxelCELoss: the release's dense voxel cross-entropy (weight 10, camera mask, count-normalised)."""

from __future__ import annotations

import math

import pytest
import torch
from mmdet3d.registry import MODELS

from lags.models.losses import LaGSVoxelCELoss


def _hand_case():
    # B=1, K=3, grid 2 x 1 x 2 = 4 voxels
    logits = torch.zeros(1, 3, 2, 1, 2, dtype=torch.float64)
    logits[0, :, 0, 0, 0] = torch.tensor([2.0, 0.0, 0.0])  # label 0
    logits[0, :, 0, 0, 1] = torch.tensor([0.0, 1.0, 0.0])  # label 2
    logits[0, :, 1, 0, 0] = torch.tensor([5.0, 5.0, 5.0])  # label 1, outside the mask
    logits[0, :, 1, 0, 1] = torch.tensor([0.0, 0.0, 3.0])  # label 255 (ignored)
    labels = torch.tensor([[[[0, 2]], [[1, 255]]]])
    mask = torch.tensor([[[[True, True]], [[False, True]]]])
    return logits, labels, mask


def _ce(z, y):
    return -(z[y] - math.log(sum(math.exp(v) for v in z)))


def test_hand_case_weighted_and_count_normalised():
    logits, labels, mask = _hand_case()
    w = [1.0, 3.0, 0.5]
    loss = LaGSVoxelCELoss(num_classes=3, loss_weight=10.0, class_weight=w)(logits, labels, mask)
    ce0 = _ce([2.0, 0.0, 0.0], 0)
    ce1 = _ce([0.0, 1.0, 0.0], 2)
    # two voxels count: the sum of the weighted CE over the COUNT (2), not over the weights (1.5)
    want = 10.0 * (w[0] * ce0 + w[2] * ce1) / 2
    assert float(loss) == pytest.approx(want, rel=1e-6)


def test_no_mask_uses_every_labelled_voxel():
    logits, labels, _ = _hand_case()
    loss = LaGSVoxelCELoss(num_classes=3, loss_weight=1.0)(logits, labels, None)
    want = (_ce([2.0, 0.0, 0.0], 0) + _ce([0.0, 1.0, 0.0], 2) + _ce([5.0, 5.0, 5.0], 1)) / 3
    assert float(loss) == pytest.approx(want, rel=1e-6)


def test_builds_from_config_and_backpropagates():
    loss_fn = MODELS.build(dict(type='LaGSVoxelCELoss', num_classes=3, loss_weight=10.0))
    logits, labels, mask = _hand_case()
    logits = logits.float().requires_grad_()
    loss = loss_fn(logits, labels, mask)
    loss.backward()
    assert logits.grad[0, :, 1, 0, 0].abs().sum() == 0  # outside the mask: no gradient
    assert logits.grad[0, :, 0, 0, 0].abs().sum() > 0


def test_empty_mask_gives_zero_with_graph():
    logits, labels, mask = _hand_case()
    logits = logits.requires_grad_()
    loss = LaGSVoxelCELoss(num_classes=3)(logits, labels, torch.zeros_like(mask))
    assert float(loss.detach()) == 0.0 and loss.requires_grad


def test_bad_inputs_are_named():
    loss_fn = LaGSVoxelCELoss(num_classes=3)
    logits, labels, mask = _hand_case()
    with pytest.raises(ValueError, match=r'logits must be \(B, 3, X, Y, Z\)'):
        loss_fn(logits[:, :2], labels, mask)
    with pytest.raises(ValueError, match='labels must be'):
        loss_fn(logits, labels[..., :1], mask)
    with pytest.raises(ValueError, match='mask must be'):
        loss_fn(logits, labels, mask[..., :1])
    with pytest.raises(ValueError, match='outside'):
        loss_fn(logits, torch.full_like(labels, 7), mask)
    with pytest.raises(ValueError, match='class_weight'):
        LaGSVoxelCELoss(num_classes=3, class_weight=[1.0, 2.0])
