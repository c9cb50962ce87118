"""Each pruning rule of the temporal Gaussian memory by hand, and the fresh-query refill count."""

from __future__ import annotations

import pytest
import torch
from mmdet3d.registry import MODELS

import lags.models  # noqa: F401  (registration)
from lags.models.temporal import LaGSGaussianPruning, num_fresh
from lags.models.temporal.pruning import hybrid_score, rank
from lags.structures import LaGSGaussianMemory
from tests.models.temporal._official import load_sge_manifest, non_persistent

OFFICIAL_RANGE = (-41.0, -41.0, -2.0, 41.0, 41.0, 6.4)


def make(means=None, opacities=None, confidence=None, age=None, num: int | None = None) -> LaGSGaussianMemory:
    """A memory whose query[:, 0] is the row index (to see which rows survive)."""
    num = (
        num if num is not None else len(next(v for v in (means, opacities, confidence, age) if v is not None))
    )
    mem = LaGSGaussianMemory.fresh(
        query=torch.arange(num, dtype=torch.float32)[:, None].repeat(1, 2),
        means=torch.zeros(num, 3) if means is None else torch.as_tensor(means, dtype=torch.float32),
        scales=torch.ones(num, 3),
        rotations=torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(num, 1),
        opacities=torch.full((num,), 0.5)
        if opacities is None
        else torch.as_tensor(opacities, dtype=torch.float32),
        logits=torch.zeros(num, 3),
    )
    if confidence is not None:
        mem = mem.replace(confidence=torch.as_tensor(confidence, dtype=torch.float32))
    if age is not None:
        mem = mem.replace(age=torch.as_tensor(age, dtype=torch.int64))
    return mem


def rows(mem: LaGSGaussianMemory) -> list[int]:
    return mem.query[:, 0].long().tolist()


# ------------------------------------------------------------------------------------- rule 1
def test_range_rule_inclusive_bounds():
    means = [
        (41.0, 0.0, 0.0),  # on the x max: kept
        (41.01, 0.0, 0.0),
        (0.0, -41.0, 0.0),  # on the y min: kept
        (0.0, 0.0, -2.0),  # on the z min: kept
        (0.0, 0.0, -2.01),
        (-41.0, 41.0, 6.4),  # the corner: kept
        (0.0, 0.0, 6.5),
        (-60.0, 0.0, 0.0),
    ]
    pruning = LaGSGaussianPruning()
    assert pruning.range_mask(make(means)).tolist() == [True, False, True, True, False, True, False, False]
    assert rows(pruning.prune_range(make(means))) == [0, 2, 3, 5]
    no_range = LaGSGaussianPruning(keep_range=None)
    assert len(no_range.prune_range(make(means))) == len(means)


def test_range_buffers_match_the_official_manifest():
    pruning = LaGSGaussianPruning()
    assert list(pruning.state_dict()) == []  # non-persistent, as in the release
    assert pruning.voxel_min.tolist() == pytest.approx(list(OFFICIAL_RANGE[:3]))
    assert pruning.voxel_max.tolist() == pytest.approx(list(OFFICIAL_RANGE[3:]))
    manifest = load_sge_manifest()
    for name in ('voxel_min', 'voxel_max'):
        record = non_persistent(manifest, f'gaussian_pruning.0.{name}')
        assert list(getattr(pruning, name).shape) == record['shape'] and record['dtype'] == 'float32'


# ------------------------------------------------------------------------------------- rule 2
def test_confidence_rule_table():
    # (confidence, opacity) -> kept with thresholds 0.01 / 0.01 (>=): either signal suffices.
    table = [((0.01, 0.0), True), ((0.0099, 0.0099), False), ((0.0, 0.01), True), ((0.5, 0.5), True),
             ((0.005, 0.009), False), ((0.0, 0.0), False)]  # fmt: skip
    mem = make(confidence=[c for (c, _), _ in table], opacities=[o for (_, o), _ in table])
    pruning = LaGSGaussianPruning()
    assert pruning.confidence_mask(mem).tolist() == [k for _, k in table]
    assert rows(pruning.prune_confidence(mem)) == [0, 2, 3]


def test_confidence_rule_age_protection():
    mem = make(confidence=[0.0, 0.0, 0.0], opacities=[0.0, 0.0, 0.0], age=[0, 1, 2])
    assert LaGSGaussianPruning(min_age=2).confidence_mask(mem).tolist() == [True, True, False]
    assert LaGSGaussianPruning(min_age=0).confidence_mask(mem).tolist() == [False, False, False]


def test_opacity_only_variant():
    # The release's pruning/opacity ablation: the threshold is on opacity alone.
    mem = make(confidence=[0.9, 0.0, 0.0], opacities=[0.005, 0.02, 0.01])
    pruning = LaGSGaussianPruning(min_confidence=None, min_opacity=0.01)
    assert pruning.confidence_mask(mem).tolist() == [False, True, True]
    off = LaGSGaussianPruning(min_confidence=None, min_opacity=None)
    assert off.confidence_mask(mem).tolist() == [True, True, True]


# ------------------------------------------------------------------------------------- rule 3
OPA = [0.1, 0.5, 0.3, 0.9]
CONF = [0.8, 0.2, 0.1, 0.0]
# ranks by hand: opacity [0, 2, 1, 3], confidence [3, 2, 1, 0]
MAX_SCORE = [3.0, 2.0, 1.0, 3.0]
SUM_SCORE = [3.0, 4.0, 2.0, 3.0]


def test_ranks_and_hybrid_scores_by_hand():
    assert rank(torch.tensor(OPA)).tolist() == [0.0, 2.0, 1.0, 3.0]
    assert rank(torch.tensor([0.5, 0.5, 0.1])).tolist() == [1.0, 2.0, 0.0]  # ties by position
    assert hybrid_score(torch.tensor(OPA), torch.tensor(CONF), 'max').tolist() == MAX_SCORE
    assert hybrid_score(torch.tensor(OPA), torch.tensor(CONF), 'sum').tolist() == SUM_SCORE
    mem = make(opacities=OPA, confidence=CONF)
    # clamp >= 1, then ** temperature
    assert LaGSGaussianPruning().topk_weights(mem).tolist() == MAX_SCORE
    assert LaGSGaussianPruning(temperature=2.0).topk_weights(mem).tolist() == [9.0, 4.0, 1.0, 9.0]
    low = make(opacities=[0.1, 0.2], confidence=[0.2, 0.1])  # ranks max(0,1)=1, max(1,0)=1
    assert LaGSGaussianPruning().topk_weights(low).tolist() == [1.0, 1.0]
    assert LaGSGaussianPruning(topk_score='opacity').topk_weights(mem).tolist() == pytest.approx(OPA)


def test_deterministic_topk_variant():
    mem = make(opacities=OPA, confidence=CONF)
    assert sorted(rows(LaGSGaussianPruning(max_kept=2, random_topk=False).prune_topk(mem))) == [0, 3]
    summed = LaGSGaussianPruning(max_kept=1, random_topk=False, hybrid_mode='sum')
    assert rows(summed.prune_topk(mem)) == [1]


def test_random_topk_draws_without_replacement_by_weight():
    mem = make(opacities=OPA, confidence=CONF)
    pruning = LaGSGaussianPruning(max_kept=3)
    g = torch.Generator().manual_seed(0)
    kept = pruning.prune_topk(mem, g)
    assert len(kept) == 3 and len(set(rows(kept))) == 3
    again = pruning.prune_topk(mem, torch.Generator().manual_seed(0))
    assert rows(again) == rows(kept)  # the generator makes it reproducible
    # One draw: P(i) = w_i / sum(w) = [3, 2, 1, 3] / 9.
    single = LaGSGaussianPruning(max_kept=1)
    draws = torch.tensor([rows(single.prune_topk(mem, g))[0] for _ in range(2000)])
    freq = torch.bincount(draws, minlength=4).double() / len(draws)
    torch.testing.assert_close(freq, torch.tensor(MAX_SCORE, dtype=torch.float64) / 9.0, rtol=0, atol=0.04)


def test_under_the_cap_nothing_is_drawn():
    mem = make(opacities=OPA, confidence=CONF)
    assert LaGSGaussianPruning(max_kept=4).prune_topk(mem) is mem
    assert LaGSGaussianPruning(max_kept=None).prune_topk(mem) is mem


# -------------------------------------------------------------------------- sequence and refill
def test_rules_apply_in_order():
    # Two Gaussians leave the range, one is neither confident nor opaque; the cap of 3 then keeps
    # all that remain (a cap before the other rules would have dropped some of them).
    mem = make(
        means=[(0, 0, 0), (50, 0, 0), (1, 1, 1), (0, 0, 9), (2, 2, 2), (3, 3, 3)],
        opacities=[0.5, 0.5, 0.5, 0.5, 0.001, 0.5],
        confidence=[0.0, 0.0, 0.0, 0.0, 0.001, 0.0],
    )
    kept = LaGSGaussianPruning(max_kept=3)(mem, torch.Generator().manual_seed(1))
    assert rows(kept) == [0, 2, 5]


def test_refill_count():
    assert num_fresh(6144) == 2048 and num_fresh(0) == 8192 and num_fresh(9000) == 0
    assert num_fresh(10, budget=16) == 6
    with pytest.raises(ValueError, match='>= 0'):
        num_fresh(-1)
    # Whatever survives, the cap of budget - min_fresh leaves >= 2048 fresh and a full budget.
    g = torch.Generator().manual_seed(0)
    pruning = MODELS.build(dict(type='LaGSGaussianPruning'))
    for num in (100, 6144, 7000):
        mem = make(
            means=(torch.rand(num, 3, generator=g) - 0.5) * torch.tensor([60.0, 60.0, 4.0]),  # all in range
            opacities=torch.rand(num, generator=g) * 0.9 + 0.05,  # all pass the confidence rule
            confidence=torch.rand(num, generator=g),
        )
        kept = pruning(mem, g)
        assert len(kept) == min(num, 6144)
        assert num_fresh(len(kept)) >= 2048 and len(kept) + num_fresh(len(kept)) == 8192


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match='keep_range must be'):
        LaGSGaussianPruning(keep_range=(0.0, 1.0))
    with pytest.raises(ValueError, match='minima must be below'):
        LaGSGaussianPruning(keep_range=(1.0, 0.0, 0.0, 0.0, 1.0, 1.0))
    with pytest.raises(ValueError, match='topk_score'):
        LaGSGaussianPruning(topk_score='age')
    with pytest.raises(ValueError, match='hybrid_mode'):
        LaGSGaussianPruning(hybrid_mode='min')
    with pytest.raises(ValueError, match='temperature'):
        LaGSGaussianPruning(temperature=0.0)
    with pytest.raises(ValueError, match='max_kept'):
        LaGSGaussianPruning(max_kept=-1)
