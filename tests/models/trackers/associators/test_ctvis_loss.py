"""CTVIS's contrastive loss on hand cases (issue 13)."""

from __future__ import annotations

import math

import pytest
import torch
from mmdet3d.registry import MODELS


def build(**kwargs):
    return MODELS.build(dict(type='CTVISContrastiveLoss', **kwargs))


def test_two_tracks_known_embeddings_equal_the_hand_value():
    # anchors q1 (id 1), q2 (id 2); keys k1 (id 1), k2 (id 2) of another frame.
    q = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    k = torch.tensor([[0.5, 0.0], [0.0, 2.0]])
    ids = torch.tensor([1, 2])
    # q1: k+ = k1 (q1.k1 = 0.5), k- = k2 (q1.k2 = 0)  -> log(1 + e^(0 - 0.5))
    # q2: k+ = k2 (2.0),          k- = k1 (0)          -> log(1 + e^(0 - 2))
    hand = (math.log(1 + math.exp(-0.5)) + math.log(1 + math.exp(-2.0))) / 2
    assert build()(q, ids, k, ids).item() == pytest.approx(hand, rel=1e-6)
    assert build(loss_weight=2.0)(q, ids, k, ids).item() == pytest.approx(2 * hand, rel=1e-6)
    # temperature 0.5 doubles every dot product
    hand_t = (math.log(1 + math.exp(-1.0)) + math.log(1 + math.exp(-4.0))) / 2
    assert build(temperature=0.5)(q, ids, k, ids).item() == pytest.approx(hand_t, rel=1e-6)


def test_several_positives_and_negatives_sum_inside_the_log():
    q = torch.tensor([[1.0, 0.0]])
    k = torch.tensor([[1.0, 0.0], [2.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    kid = torch.tensor([7, 7, 8, 9])
    # sims: +: 1, 2; -: 0, -1 -> sum over pairs exp(s- - s+)
    pairs = [math.exp(n - p) for p in (1.0, 2.0) for n in (0.0, -1.0)]
    assert build()(q, torch.tensor([7]), k, kid).item() == pytest.approx(math.log(1 + sum(pairs)), rel=1e-6)


def test_normalize_uses_cosine_and_gradients_flow():
    q = torch.tensor([[3.0, 0.0]], requires_grad=True)
    k = torch.tensor([[2.0, 0.0], [0.0, 5.0]])
    loss = build(normalize=True)(q, torch.tensor([1]), k, torch.tensor([1, 2]))
    assert loss.item() == pytest.approx(math.log(1 + math.exp(0.0 - 1.0)), rel=1e-6)
    loss.backward()
    assert q.grad is not None


def test_no_usable_anchor_gives_zero_in_the_graph_and_bad_shapes_raise():
    q = torch.ones(2, 3, requires_grad=True)
    loss = build()(q, torch.tensor([1, 1]), torch.ones(1, 3), torch.tensor([1]))  # no negatives
    assert loss.item() == 0.0 and loss.requires_grad
    with pytest.raises(ValueError, match='keys'):
        build()(q, torch.tensor([1, 1]), torch.ones(1, 4), torch.tensor([1]))
    with pytest.raises(ValueError, match='anchor_ids'):
        build()(q, torch.tensor([1]), torch.ones(1, 3), torch.tensor([1]))
    with pytest.raises(ValueError, match='temperature'):
        build(temperature=0.0)
