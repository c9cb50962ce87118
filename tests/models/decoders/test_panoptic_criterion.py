"""LaGSPanopticCriterion: targets, matching through the losses, weights, empty frames."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from mmdet3d.registry import MODELS
from mmengine.structures import InstanceData

from lags.models.task_modules import encode_boxes_3d

from .conftest import GRID, as_sample, empty_gt, paper_criterion_cfg, scene_gt

THINGS = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10)
STUFF = (0, 11, 12, 13, 14, 15, 16)
BIG = 12.0


CLASSES = dict(thing_classes=THINGS, stuff_classes=STUFF, free_label=17)


def _criterion(**kw):
    return MODELS.build(paper_criterion_cfg(num_match_points=64, **CLASSES, **kw))


def _losses(crit, layers, volume, gts, **kw) -> dict:
    return crit(layers, volume, [as_sample(g) for g in gts], **kw).losses


def _perfect(
    gt: dict, q_inst: int = 6, q_sem: int = 4, inst_slots=(4, 0, 2), sem_slots=(3, 1), chans: int = 8
):
    """A prediction that is right for every GT instance / stuff class, at the given query slots."""
    inst_ids, stuff = gt['gt_instance_ids'].tolist(), (11, 16)
    volume = torch.full((1, chans, *GRID), -BIG)
    for k, iid in enumerate(inst_ids):
        volume[0, k][gt['gt_pano_inst'] == iid] = BIG
    for k, cls in enumerate(stuff):
        volume[0, len(inst_ids) + k][gt['gt_pano_sem'] == cls] = BIG
    inst_logits = torch.full((1, q_inst, len(THINGS)), -BIG)
    inst_embed = torch.zeros(1, q_inst, chans)
    inst_boxes = torch.zeros(1, q_inst, 10)
    codes = encode_boxes_3d(gt['gt_bboxes_3d'])
    for k, slot in enumerate(inst_slots):
        inst_logits[0, slot, THINGS.index(int(gt['gt_labels_3d'][k]))] = BIG
        inst_embed[0, slot, k] = 1.0
        inst_boxes[0, slot] = codes[k]
    sem_logits = torch.full((1, q_sem, len(STUFF)), -BIG)
    sem_embed = torch.zeros(1, q_sem, chans)
    for k, slot in enumerate(sem_slots):
        sem_logits[0, slot, STUFF.index(stuff[k])] = BIG
        sem_embed[0, slot, len(inst_ids) + k] = 1.0
    layer = dict(
        inst_cls_logits=inst_logits,
        inst_mask_embed=inst_embed,
        inst_boxes=inst_boxes,
        sem_cls_logits=sem_logits,
        sem_mask_embed=sem_embed,
    )
    return layer, volume


def _random_layer(q_inst=6, q_sem=4, chans=8, requires_grad=False):
    torch.manual_seed(0)
    tensors = dict(
        inst_cls_logits=torch.randn(1, q_inst, len(THINGS)),
        inst_mask_embed=torch.randn(1, q_inst, chans),
        inst_boxes=torch.randn(1, q_inst, 10),
        sem_cls_logits=torch.randn(1, q_sem, len(STUFF)),
        sem_mask_embed=torch.randn(1, q_sem, chans),
    )
    return {k: v.requires_grad_(requires_grad) for k, v in tensors.items()}


def test_targets_visible_region_and_boxless_instance():
    gt = scene_gt()
    gt['gt_pano_inst'][7, 0, 1], gt['gt_pano_sem'][7, 0, 1] = 12, 7  # a pedestrian without a box
    gt['gt_pano_sem'][0, 7, 1] = 255  # ignored voxel
    t = _criterion().prepare_targets(as_sample(gt), GRID, torch.device('cpu'))
    assert len(t['vis_idx']) == 8 * 8 * 3 - 1  # top layer invisible, one ignored voxel
    inst = t['inst']
    assert inst.labels.tolist() == [3, 3, 6, 6]  # logit indices of car, car, pedestrian, pedestrian
    assert inst.bboxes_valid.tolist() == [True, True, True, False]
    assert inst.masks.sum(1).tolist() == [8, 2, 2, 1]  # all instance voxels lie at z 1..2 (visible)
    assert t['sem'].labels.tolist() == [STUFF.index(11), STUFF.index(16)]
    # road: the z = 0 floor less the 2x2 vegetation column; vegetation: the column at z 0..2 (z 3 invisible)
    assert t['sem'].masks.sum(1).tolist() == [64 - 4, 4 * 3]


def test_empty_frame_losses_finite_and_class_loss_positive():
    crit = _criterion()
    layer = _random_layer(requires_grad=True)
    volume = torch.randn(1, 8, *GRID, requires_grad=True)
    losses = _losses(crit, [layer, layer], volume, [empty_gt()])
    assert set(losses) == {
        p + k
        for p in ('', 'd0.')
        for k in (
            'loss_inst_cls',
            'loss_inst_box',
            'loss_inst_mask',
            'loss_inst_dice',
            'loss_sem_cls',
            'loss_sem_mask',
            'loss_sem_dice',
        )
    }
    assert all(torch.isfinite(v) for v in losses.values())
    assert losses['loss_inst_cls'] > 0 and losses['loss_sem_cls'] > 0
    for k in ('loss_inst_box', 'loss_inst_mask', 'loss_inst_dice', 'loss_sem_mask', 'loss_sem_dice'):
        assert losses[k] == 0
    sum(losses.values()).backward()
    assert torch.isfinite(layer['inst_cls_logits'].grad).all() and torch.isfinite(volume.grad).all()


def test_invisible_frame_losses_finite():
    gt = scene_gt()
    gt['mask_camera'][:] = False
    losses = _losses(_criterion(), [_random_layer()], torch.randn(1, 8, *GRID), [gt])
    assert all(torch.isfinite(v) for v in losses.values())
    assert losses['loss_inst_box'] > 0  # boxes are supervised even when no voxel is visible


def test_non_empty_frame_every_loss_positive():
    losses = _losses(_criterion(), [_random_layer()], torch.randn(1, 8, *GRID), [scene_gt()])
    for k, v in losses.items():
        assert torch.isfinite(v) and v > 0, k


def test_perfect_prediction_beats_shuffled_one():
    gt = scene_gt()
    crit = _criterion()
    layer, volume = _perfect(gt)
    perfect = _losses(crit, [layer], volume, [gt])
    for k in ('loss_inst_box', 'loss_inst_mask', 'loss_inst_dice', 'loss_sem_mask', 'loss_sem_dice'):
        assert perfect[k] < 1e-3, (k, float(perfect[k]))
    # Swap the masks of the three instance queries (class and box stay): no assignment is right for all.
    shuffled = dict(layer)
    emb = layer['inst_mask_embed'].clone()
    emb[0, [4, 0, 2]] = layer['inst_mask_embed'][0, [0, 2, 4]]
    shuffled['inst_mask_embed'] = emb
    # Swap the stuff classes of the two semantic queries.
    sem = layer['sem_cls_logits'].clone()
    sem[0, [3, 1]] = layer['sem_cls_logits'][0, [1, 3]]
    shuffled['sem_cls_logits'] = sem
    worse = _losses(crit, [shuffled], volume, [gt])
    inst = lambda d: sum(v for k, v in d.items() if 'inst' in k)  # noqa: E731
    assert inst(worse) > inst(perfect) + 1.0
    assert worse['loss_sem_cls'] > perfect['loss_sem_cls'] + 1.0


def test_mask_losses_hand_computed_with_pos_weight_and_visible_region():
    gt = scene_gt()
    keep = gt['gt_instance_ids'] == 9
    gt.update(
        gt_bboxes_3d=gt['gt_bboxes_3d'][keep],
        gt_labels_3d=gt['gt_labels_3d'][keep],
        gt_instance_ids=gt['gt_instance_ids'][keep],
    )
    gt['gt_pano_inst'][gt['gt_pano_inst'] != 9] = 0
    torch.manual_seed(3)
    layer = _random_layer(q_inst=1)
    volume = torch.randn(1, 8, *GRID)
    losses = _losses(_criterion(), [layer], volume, [gt])
    logits = torch.einsum('c,cxyz->xyz', layer['inst_mask_embed'][0, 0], volume[0])
    vis = gt['mask_camera']
    target = (gt['gt_pano_inst'] == 9)[vis].float()
    expected_bce = 100.0 * F.binary_cross_entropy_with_logits(
        logits[vis], target, pos_weight=torch.tensor(8.0)
    )
    prob = logits[vis].sigmoid()
    expected_dice = 5.0 * (1 - (2 * (prob * target).sum() + 1) / (prob.sum() + target.sum() + 1))
    torch.testing.assert_close(losses['loss_inst_mask'], expected_bce)
    torch.testing.assert_close(losses['loss_inst_dice'], expected_dice)
    code_w = torch.tensor([1.0] * 8 + [0.2] * 2)
    target_box = encode_boxes_3d(gt['gt_bboxes_3d'])[0]
    expected_box = 0.25 * ((layer['inst_boxes'][0, 0] - target_box).abs() * code_w).sum()
    torch.testing.assert_close(losses['loss_inst_box'], expected_box)


def test_bad_gt_raises():
    crit = _criterion()
    gt = scene_gt()
    del gt['mask_camera']
    with pytest.raises(KeyError, match='mask_camera'):
        crit.prepare_targets(as_sample(gt), GRID, torch.device('cpu'))
    gt = scene_gt()
    gt['gt_labels_3d'] = torch.tensor([4, 11, 7])
    with pytest.raises(ValueError, match=r'classes \[11\] outside thing_classes'):
        crit.prepare_targets(as_sample(gt), GRID, torch.device('cpu'))
    with pytest.raises(ValueError, match='gt_pano_sem has shape'):
        crit.prepare_targets(as_sample(scene_gt()), (8, 8, 5), torch.device('cpu'))
    with pytest.raises(ValueError, match='disjoint'):
        MODELS.build(paper_criterion_cfg(**dict(CLASSES, stuff_classes=(0, 4))))


def test_track_queries_keep_their_gt_and_lost_tracks_are_negatives():
    gt = scene_gt()  # GT ids 3, 9, 5 at index 0, 1, 2
    layer, volume = _perfect(gt, inst_slots=(4, 0, 2))
    crit = _criterion()
    targets = crit.prepare_targets(as_sample(gt), GRID, torch.device('cpu'))
    feats = volume[0].flatten(1)[:, targets['vis_idx']]
    pred = InstanceData(scores=layer['inst_cls_logits'][0], bboxes=layer['inst_boxes'][0])
    inds_free = crit._match_instances(pred, targets['inst'], feats, layer['inst_mask_embed'][0], None)
    assert inds_free.tolist() == [2, 0, 3, 0, 1, 0]  # the perfect slots win without tracks
    # Query 1 is a track of GT id 9 (index 1), query 0 a track whose GT (id 77) is gone.
    inds = crit._match_instances(
        pred, targets['inst'], feats, layer['inst_mask_embed'][0], torch.tensor([77, 9])
    )
    assert inds[0] == 0  # lost track: negative, although it predicts GT 9 perfectly
    assert inds[1] == 2  # keeps GT id 9
    assert inds[2:].tolist() == [3, 0, 1, 0]  # the other GT go to the detection queries
    result = crit([layer], volume, [as_sample(gt)], track_gt_ids=[torch.tensor([77, 9])])
    assert result.losses['loss_inst_mask'] > 1.0  # the track's (wrong) mask is now supervised
    # The assignment in GT ids (0 = NO_GT): query 1 keeps id 9, the detections take 3 and 5.
    assert result.assigned_ids[0].tolist() == [0, 9, 5, 0, 3, 0]


def test_decoder_loss_checks_track_gt_ids(decoder_cfg):
    dec = MODELS.build(
        decoder_cfg(
            num_instance_queries=2,
            num_semantic_queries=2,
            num_layers=1,
            embed_dims=8,
            num_heads=2,
            ffn_dims=16,
            deform_heads=2,
            deform_points=1,
            pos_num_feats=4,
        )
    )
    layer, volume = _perfect(scene_gt(), q_inst=4, q_sem=2, inst_slots=(3, 0, 2), sem_slots=(1, 0))
    out = dict(layers=[layer], volume=volume, num_track_queries=2)
    assert torch.isfinite(
        dec.loss(out, [as_sample(scene_gt())], track_gt_ids=[torch.tensor([3, 0])]).losses['loss_inst_cls']
    )
    with pytest.raises(ValueError, match='track_gt_ids'):
        dec.loss(out, [as_sample(scene_gt())], track_gt_ids=[torch.tensor([3])])
