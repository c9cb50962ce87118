"""GaussianSemanticLoss's release options: all voxels, count normalisation, [eps, 1 - eps] clamp and
per-class weights (the default behaviour is tested in tests/models/encoders/)."""

from __future__ import annotations

import math

import pytest
import torch

from lags.models.losses import GaussianSemanticLoss


def _hand_case():
    # K=3 with free=2: semantic_probs holds classes 0, 1; free = 1 - occupancy. 3 voxels (1 x 3 x 1).
    probs = torch.tensor([[0.6, 0.2], [0.1, 0.1], [0.0, 0.5]], dtype=torch.float64)  # (V, 2)
    occ = torch.tensor([0.8, 0.2, 0.5], dtype=torch.float64)
    semantic_probs = probs.T.reshape(1, 2, 1, 3, 1)
    occupancy = occ.reshape(1, 1, 3, 1)
    labels = torch.tensor([0, 2, 1]).reshape(1, 1, 3, 1)
    mask = torch.tensor([True, False, False]).reshape(1, 1, 3, 1)
    return semantic_probs, occupancy, labels, mask


def test_all_voxels_count_normalised_matches_the_release_formula():
    loss_fn = GaussianSemanticLoss(
        num_classes=3, free_class=2, free_weight=0.25, loss_weight=10.0, visible_only=False, normalize='count'
    )
    sp, occ, labels, mask = _hand_case()
    # p(label): voxel 0 -> 0.6 (class 0), voxel 1 -> 1 - 0.2 = 0.8 (free), voxel 2 -> 0.5 (class 1)
    want = 10.0 * (-math.log(0.6) - 0.25 * math.log(0.8) - math.log(0.5)) / 3
    assert float(loss_fn(sp, occ, labels, mask)) == pytest.approx(want, rel=1e-12)
    # the mask is not used: None is accepted and gives the same value
    assert float(loss_fn(sp, occ, labels, None)) == pytest.approx(want, rel=1e-12)


def test_all_voxels_weight_normalised_and_default_unchanged():
    sp, occ, labels, mask = _hand_case()
    all_vox = GaussianSemanticLoss(num_classes=3, free_class=2, loss_weight=1.0, visible_only=False)
    want = (-math.log(0.6) - 0.25 * math.log(0.8) - math.log(0.5)) / (1 + 0.25 + 1)
    assert float(all_vox(sp, occ, labels, mask)) == pytest.approx(want, rel=1e-12)
    visible = GaussianSemanticLoss(num_classes=3, free_class=2, loss_weight=1.0)  # default: visible only
    assert float(visible(sp, occ, labels, mask)) == pytest.approx(-math.log(0.6), rel=1e-12)
    with pytest.raises(ValueError, match='mask is required'):
        visible(sp, occ, labels, None)


def test_class_weight_and_upper_clamp():
    sp, occ, labels, mask = _hand_case()
    sp = sp.clone()
    sp[0, 0, 0, 0, 0] = 1.0  # p = 1 for voxel 0: the release clamps it to 1 - eps
    w = [2.0, 3.0, 0.5]
    loss_fn = GaussianSemanticLoss(
        num_classes=3,
        free_class=2,
        loss_weight=1.0,
        visible_only=False,
        normalize='count',
        clamp_max=True,
        class_weight=w,
        eps=1e-3,
    )
    want = (-2.0 * math.log(1 - 1e-3) - 0.5 * math.log(0.8) - 3.0 * math.log(0.5)) / 3
    assert float(loss_fn(sp, occ, labels, mask)) == pytest.approx(want, rel=1e-12)
    with pytest.raises(ValueError, match='class_weight'):
        GaussianSemanticLoss(num_classes=3, free_class=2, class_weight=[1.0])
    with pytest.raises(ValueError, match='normalize'):
        GaussianSemanticLoss(normalize='sum')
