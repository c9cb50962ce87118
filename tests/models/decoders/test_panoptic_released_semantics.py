"""Released-code variants of the panoptic classes, criterion and merge.

* semantic queries classifying over every class (``PanopticClasses.semantic``, the criterion's and
  the fusion head's ``semantic_classes``): thing classes and ``free`` get semantic targets;
* the released "joint argmax" merge (``merge_mode='joint'``) next to the paper's "instances
  override stuff" (``'override'``), on a hand-computed 2 x 2 x 1 volume.
"""

from __future__ import annotations

import math

import pytest
import torch
from mmdet3d.registry import MODELS
from mmengine.structures import InstanceData

from lags.models.decoders import MERGE_MODES, merge_panoptic
from lags.structures import PanopticClasses

from .conftest import GRID, as_sample, paper_criterion_cfg, scene_gt

THINGS, STUFF, FREE = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10), (0, 11, 12, 13, 14, 15, 16), 17
ALL_NUSC = tuple(range(18))  # the released semantic logits: every class, free included
CLASSES = dict(thing_classes=THINGS, stuff_classes=STUFF, free_label=FREE)


def _logit(p: float) -> float:
    return math.log(p / (1.0 - p))


# ----------------------------------------------------------------------------- PanopticClasses
def test_semantic_classes_default_to_stuff_and_may_cover_every_class():
    paper = PanopticClasses.of(THINGS, STUFF, FREE)
    assert paper.semantic == STUFF and paper.num_semantic == 7 == paper.num_stuff
    released = PanopticClasses.of(THINGS, STUFF, FREE, ALL_NUSC)
    assert released.num_semantic == 18 and released.num_stuff == 7
    assert released.semantic_label(torch.tensor([0, 4, 17])).tolist() == [0, 4, 17]
    # classes without a semantic logit map to the background index
    assert paper.semantic_index(torch.tensor([11, 4, 17, 0])).tolist() == [1, 7, 7, 0]
    assert released.semantic_index(torch.tensor([11, 4, 17])).tolist() == [11, 4, 17]
    waymo = PanopticClasses.of((1, 2, 4), (0, 3, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14), 15, range(16))
    assert waymo.num_semantic == 16


def test_bad_semantic_classes_raise():
    with pytest.raises(ValueError, match='lack the stuff classes'):
        PanopticClasses.of(THINGS, STUFF, FREE, (0, 11, 12))
    with pytest.raises(ValueError, match='may only hold'):
        PanopticClasses.of(THINGS, STUFF, FREE, (*STUFF, 30))
    with pytest.raises(ValueError, match='must not repeat'):
        PanopticClasses.of(THINGS, STUFF, FREE, (*STUFF, 11))


# ----------------------------------------------------------------------------- merge
# 2 x 2 x 1 volume, voxels v0 = (0, 0), v1 = (0, 1), v2 = (1, 0), v3 = (1, 1).
# One car query (score 0.3, mask 0.9 0.9 0.6 0.2) and one road query (score 0.9, mask 0.4 0.8 0.9 0.9).
#  override: road fires on v1-v3 (> 0.5), the car on v0-v2 and overrides -> car car car road.
#  joint:    score * mask, car 0.27 0.27 0.18 0.06 vs road 0.36 0.72 0.81 0.81: road dominates
#            everywhere; its mask fires on v1-v3 only, so v0 (dominated by road, which does not fire
#            there) is free -> free road road road, no instance.
SMALL_THINGS, SMALL_STUFF = (4, 7), (11, 16)
CAR_MASK, ROAD_MASK = [0.9, 0.9, 0.6, 0.2], [0.4, 0.8, 0.9, 0.9]


def _vol(values):
    return torch.tensor(values).view(-1, 2, 2, 1)


def _merge_small(mode, sem_cls=((0.9, 0.0),), semantic=SMALL_STUFF, sem_masks=(ROAD_MASK,), **kw):
    return merge_panoptic(
        torch.tensor([[0.3, 0.0]]),
        _vol([CAR_MASK]),
        torch.tensor(sem_cls),
        _vol(list(sem_masks)),
        SMALL_THINGS,
        semantic,
        FREE,
        mode=mode,
        **kw,
    )


def test_override_and_joint_argmax_differ_as_hand_computed():
    sem, inst = _merge_small('override')
    assert sem.shape == (2, 2, 1)
    assert sem.flatten().tolist() == [4, 4, 4, 11] and inst.flatten().tolist() == [1, 1, 1, 0]
    sem, inst = _merge_small('joint')
    assert sem.flatten().tolist() == [FREE, 11, 11, 11] and inst.flatten().tolist() == [0, 0, 0, 0]
    assert MERGE_MODES == ('override', 'joint')


def test_joint_argmax_confident_instance_wins_and_ties_go_to_the_instance():
    # Car score 0.95: 0.95 * 0.9 = 0.855 > 0.9 * 0.8 = 0.72 on v1, v0 (0.855 vs 0.36) -> car on v0, v1;
    # v2: 0.57 < 0.81 -> road; v3: road.
    sem, inst = merge_panoptic(
        torch.tensor([[0.95, 0.0]]),
        _vol([CAR_MASK]),
        torch.tensor([[0.9, 0.0]]),
        _vol([ROAD_MASK]),
        SMALL_THINGS,
        SMALL_STUFF,
        FREE,
        mode='joint',
    )
    assert sem.flatten().tolist() == [4, 4, 11, 11] and inst.flatten().tolist() == [1, 1, 0, 0]
    # Equal score * mask everywhere: the instance query (first in the pool) wins.
    sem, inst = merge_panoptic(
        torch.tensor([[0.5, 0.0]]),
        _vol([[0.8] * 4]),
        torch.tensor([[0.5, 0.0]]),
        _vol([[0.8] * 4]),
        SMALL_THINGS,
        SMALL_STUFF,
        FREE,
        mode='joint',
    )
    assert sem.flatten().tolist() == [4] * 4 and inst.flatten().tolist() == [1] * 4


def test_joint_argmax_applies_each_query_kinds_mask_threshold():
    # stuff_mask_thr 0.3 lets road fire on v0 (0.4), where it dominates the car in the joint argmax.
    sem, _ = _merge_small('joint', stuff_mask_thr=0.3)
    assert sem.flatten().tolist() == [11, 11, 11, 11]
    # mask_thr 0.95: the car never fires, whichever mode.
    sem, inst = _merge_small('override', mask_thr=0.95)
    assert sem.flatten().tolist() == [FREE, 11, 11, 11] and not inst.any()


@pytest.mark.parametrize('mode', MERGE_MODES)
def test_semantic_queries_of_thing_classes_and_free_are_dropped(mode):
    # Semantic logits over every class of the small set (car, ped, road, veg, free). Query 0 says "car"
    # (0.99) and query 1 "free" (0.99) with masks everywhere, query 2 "road" (0.9): only road may label.
    semantic = (4, 7, 11, 16, FREE)
    sem_cls = ((0.99, 0, 0, 0, 0), (0, 0, 0, 0, 0.99), (0, 0, 0.9, 0, 0))
    sem_masks = ([0.99] * 4, [0.99] * 4, ROAD_MASK)
    sem, inst = _merge_small(mode, sem_cls=sem_cls, semantic=semantic, sem_masks=sem_masks)
    expected = [4, 4, 4, 11] if mode == 'override' else [FREE, 11, 11, 11]
    assert sem.flatten().tolist() == expected
    assert inst.flatten().tolist() == ([1, 1, 1, 0] if mode == 'override' else [0, 0, 0, 0])


def test_merge_rejects_a_bad_mode_and_class_count():
    with pytest.raises(ValueError, match='merge mode'):
        _merge_small('argmax')
    with pytest.raises(ValueError, match='semantic_classes has 3'):
        _merge_small('joint', semantic=(11, 16, FREE))


# ----------------------------------------------------------------------------- fusion head
def _small_decoded(num_sem_logits: int, road_index: int):
    """Decoder outputs that give the car / road probabilities of the 2 x 2 x 1 case (C = 2)."""
    volume = torch.stack([_vol([CAR_MASK])[0], _vol([ROAD_MASK])[0]]).logit()[None]  # (1, 2, 2, 2, 1)
    inst_logits = torch.full((1, 1, 2), -20.0)
    inst_logits[0, 0, 0] = _logit(0.3)
    sem_logits = torch.full((1, 1, num_sem_logits), -20.0)
    sem_logits[0, 0, road_index] = _logit(0.9)
    layer = dict(
        inst_cls_logits=inst_logits,
        inst_mask_embed=torch.tensor([[[1.0, 0.0]]]),
        inst_boxes=torch.zeros(1, 1, 10),
        sem_cls_logits=sem_logits,
        sem_mask_embed=torch.tensor([[[0.0, 1.0]]]),
    )
    return dict(layers=[layer]), volume


def _small_head(**kw):
    return MODELS.build(
        dict(
            type='LaGSPanopticFusionHead',
            thing_classes=SMALL_THINGS,
            stuff_classes=SMALL_STUFF,
            free_label=FREE,
            **kw,
        )
    )


def test_fusion_head_merge_modes_and_all_class_semantics():
    decoded, volume = _small_decoded(2, 0)
    [paper] = _small_head()(decoded, volume)  # defaults: stuff semantics, override
    assert paper['pano_sem'].flatten().tolist() == [4, 4, 4, 11]
    assert paper['pano_inst'].flatten().tolist() == [1, 1, 1, 0]
    semantic = (4, 7, 11, 16, FREE)
    decoded, volume = _small_decoded(len(semantic), 2)
    [released] = _small_head(semantic_classes=semantic, merge_mode='joint', chunk_voxels=3)(decoded, volume)
    assert released['pano_sem'].flatten().tolist() == [FREE, 11, 11, 11]
    assert not released['pano_inst'].any()
    # the instance outputs do not depend on the merge mode
    assert released['inst_labels'].tolist() == [4] and released['inst_query_idx'].tolist() == [0]


def test_fusion_head_checks_semantic_logit_count_and_mode():
    decoded, volume = _small_decoded(2, 0)
    with pytest.raises(ValueError, match='2 semantic logits, the fusion head 2 thing / 5 semantic'):
        _small_head(semantic_classes=(4, 7, 11, 16, FREE))(decoded, volume)
    with pytest.raises(ValueError, match='merge_mode'):
        _small_head(merge_mode='instances_first')


# ----------------------------------------------------------------------------- criterion
def _criterion(**kw):
    return MODELS.build(paper_criterion_cfg(**{'num_match_points': 64, **CLASSES, **kw}))


def test_semantic_targets_over_every_class_include_things_and_free():
    gt = scene_gt()  # road 11, vegetation 16, cars (4) ids 3 and 9, pedestrian (7) id 5, free 17
    sample = as_sample(gt)
    paper = _criterion().prepare_targets(sample, GRID, torch.device('cpu'))
    assert paper['sem'].labels.tolist() == [STUFF.index(11), STUFF.index(16)]
    released = _criterion(semantic_classes=ALL_NUSC).prepare_targets(sample, GRID, torch.device('cpu'))
    sem = released['sem']
    assert sem.labels.tolist() == [4, 7, 11, 16, 17]  # logit index = dataset class here
    visible_sem = gt['gt_pano_sem'].flatten()[released['vis_idx']]
    for label, mask in zip(sem.labels.tolist(), sem.masks):
        assert torch.equal(mask, visible_sem == label)
    # the car region is both cars together (2*2*2 + 2*1*1 voxels, all visible)
    assert int(sem.masks[0].sum()) == 10
    # the instance targets are unchanged
    assert torch.equal(released['inst'].instance_ids, paper['inst'].instance_ids)


def _layer(num_sem_logits: int, q_inst: int = 6, q_sem: int = 8, chans: int = 8):
    torch.manual_seed(0)
    return dict(
        inst_cls_logits=torch.randn(1, q_inst, len(THINGS)),
        inst_mask_embed=torch.randn(1, q_inst, chans),
        inst_boxes=torch.randn(1, q_inst, 10),
        sem_cls_logits=torch.randn(1, q_sem, num_sem_logits, requires_grad=True),
        sem_mask_embed=torch.randn(1, q_sem, chans, requires_grad=True),
    )


def test_released_semantic_losses_and_costs_over_every_class():
    # The released semantic matching costs: focal class 2 + mask BCE 5 + dice 5, on all visible voxels.
    released_costs = [
        dict(type='mmdet.FocalLossCost', alpha=0.25, gamma=2.0, weight=2.0),
        dict(type='mmdet.CrossEntropyLossCost', use_sigmoid=True, weight=5.0),
        dict(type='mmdet.DiceCost', pred_act=True, eps=1e-3, naive_dice=True, weight=5.0),
    ]
    crit = _criterion(
        semantic_classes=ALL_NUSC,
        num_match_points=None,
        sem_assigner=dict(type='LaGSHungarianAssigner3D', match_costs=released_costs),
    )
    layer = _layer(18)
    torch.manual_seed(1)
    volume = torch.randn(1, 8, *GRID)
    losses = crit([layer], volume, [as_sample(scene_gt())]).losses
    assert all(torch.isfinite(v) for v in losses.values())
    assert losses['loss_sem_cls'].item() > 0 and losses['loss_sem_mask'].item() > 0
    losses['loss_sem_cls'].backward()
    assert layer['sem_cls_logits'].grad.abs().sum() > 0
    # 5 semantic GT (car, pedestrian, road, vegetation, free): 5 semantic queries are matched, and
    # matching on every voxel is deterministic.
    again = crit([layer], volume, [as_sample(scene_gt())]).losses
    assert torch.equal(again['loss_sem_mask'], losses['loss_sem_mask'])


def test_released_semantic_matching_assigns_thing_and_free_regions():
    # Perfect semantic queries for the 5 present classes at slots 6, 0, 3, 1, 5 (8 queries).
    gt = scene_gt()
    present, slots = (4, 7, 11, 16, 17), (6, 0, 3, 1, 5)
    chans, big = 8, 12.0
    volume = torch.full((1, chans, *GRID), -big)
    layer = _layer(18, chans=chans)
    sem_logits = torch.full((1, 8, 18), -big)
    sem_embed = torch.zeros(1, 8, chans)
    for k, (cls, slot) in enumerate(zip(present, slots)):
        volume[0, k][gt['gt_pano_sem'] == cls] = big
        sem_logits[0, slot, cls] = big
        sem_embed[0, slot, k] = 1.0
    layer.update(sem_cls_logits=sem_logits, sem_mask_embed=sem_embed)
    crit = _criterion(semantic_classes=ALL_NUSC, num_match_points=None)
    targets = [crit.prepare_targets(as_sample(gt), GRID, volume.device)]
    feats = [volume[0].flatten(1)[:, targets[0]['vis_idx']]]
    inds = crit._match(
        crit.sem_assigner,
        InstanceData(scores=sem_logits[0]),
        targets[0]['sem'],
        feats[0],
        sem_embed[0],
    )
    assert [int(inds[s]) for s in slots] == [1, 2, 3, 4, 5]  # GT k + 1 in target (logit) order
    losses, _ = crit.loss_layer(layer, feats, targets)
    assert float(losses['loss_sem_dice']) < 1e-3 and float(losses['loss_sem_mask']) < 1e-3


def test_criterion_rejects_semantic_logits_of_the_wrong_size():
    crit = _criterion(semantic_classes=ALL_NUSC)
    with pytest.raises(ValueError, match='7 semantic logits, the criterion 10 thing classes / 18 semantic'):
        crit([_layer(len(STUFF))], torch.randn(1, 8, *GRID), [as_sample(scene_gt())])
    with pytest.raises(ValueError, match='num_match_points must be positive or None'):
        _criterion(num_match_points=0)
