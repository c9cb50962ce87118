"""LaGSPanopticFusionHead: the inference merge of the decoder outputs, with or without track ids."""

from __future__ import annotations

import pytest
import torch
from mmdet3d.registry import MODELS

from lags.models.decoders import LaGSPanopticFusionHead

from .conftest import GRID, scene_gt
from .test_panoptic_criterion import STUFF, THINGS, _perfect


def _head(**kw) -> LaGSPanopticFusionHead:
    return MODELS.build(
        dict(type='LaGSPanopticFusionHead', thing_classes=THINGS, stuff_classes=STUFF, free_label=17, **kw)
    )


def test_perfect_predictions_give_back_the_gt_labelling():
    gt = scene_gt()
    layer, volume = _perfect(gt, chans=8)
    [pred] = _head()(dict(layers=[layer]), volume)
    assert set(pred) == {
        'pano_sem',
        'pano_inst',
        'inst_query_idx',
        'inst_scores',
        'inst_labels',
        'inst_boxes',
    }
    assert pred['pano_sem'].shape == GRID and pred['pano_sem'].dtype == torch.long
    assert torch.equal(pred['pano_sem'], gt['gt_pano_sem'])
    slot_of_id = {3: 4, 9: 0, 5: 2}  # ids default to query index + 1
    expected_inst = gt['gt_pano_inst'].clone()
    for iid, slot in slot_of_id.items():
        expected_inst[gt['gt_pano_inst'] == iid] = slot + 1
    assert torch.equal(pred['pano_inst'], expected_inst)
    assert sorted(pred['inst_query_idx'].tolist()) == [0, 2, 4]
    assert sorted(pred['inst_labels'].tolist()) == [4, 4, 7]  # dataset classes, not logit indices
    torch.testing.assert_close(pred['inst_boxes'][pred['inst_query_idx'] == 0][0], gt['gt_bboxes_3d'][1])


def test_track_ids_and_chunking():
    gt = scene_gt()
    layer, volume = _perfect(gt, chans=8)
    [pred] = _head()(dict(layers=[layer]), volume)
    [pred_t] = _head()(dict(layers=[layer]), volume, inst_ids=[torch.arange(100, 106)])
    assert set(pred_t['pano_inst'].unique().tolist()) == {0, 100, 102, 104}
    # Merging in chunks of voxels changes nothing.
    [pred_c] = _head(chunk_voxels=7)(dict(layers=[layer]), volume)
    assert torch.equal(pred_c['pano_sem'], pred['pano_sem']) and torch.equal(
        pred_c['pano_inst'], pred['pano_inst']
    )


def test_tracked_scores_keep_only_the_reported_tracks():
    gt = scene_gt()
    layer, volume = _perfect(gt, chans=8)
    logits = layer['inst_cls_logits'][0]
    # The tracker reports queries 4 (id 31) and 2 (id 12); query 0 is not reported.
    probs, ids = LaGSPanopticFusionHead.tracked_scores(
        6, len(THINGS), torch.tensor([4, 2]), torch.tensor([31, 12]), logits[[4, 2]]
    )
    assert ids.tolist() == [0, 0, 12, 0, 31, 0]
    torch.testing.assert_close(probs[4], logits[4].sigmoid())
    assert (probs[[0, 1, 3, 5]] == 0).all()
    [pred] = _head()(dict(layers=[layer]), volume, inst_ids=[ids], inst_probs=[probs])
    assert set(pred['pano_inst'].unique().tolist()) == {0, 12, 31}
    unreported = gt['gt_pano_inst'] == 9  # the car of query 0 falls back to its stuff / free label
    assert (pred['pano_inst'][unreported] == 0).all() and not (pred['pano_sem'][unreported] == 4).any()


def test_invalid_queries_are_dropped_and_thresholds_are_strict():
    gt = scene_gt()
    layer, volume = _perfect(gt, chans=8)
    [pred] = _head()(dict(layers=[layer]), volume)
    valid = torch.ones(6, dtype=torch.bool)
    valid[0] = False  # the release's instance_valid: query 0 (the car of GT id 9) is not reported
    [pred_v] = _head()(dict(layers=[layer]), volume, inst_valid=[valid])
    assert 0 not in pred_v['inst_query_idx'].tolist() and 1 not in pred_v['pano_inst'].unique().tolist()
    assert 1 in pred['pano_inst'].unique().tolist()
    # a score exactly at the threshold is dropped (the release keeps score > threshold)
    top = float(layer['inst_cls_logits'][0, 0].sigmoid().max())
    [pred_t] = _head(score_thr=top)(dict(layers=[layer]), volume)
    assert 0 not in pred_t['inst_query_idx'].tolist()


def test_merge_logits_matches_forward():
    gt = scene_gt()
    layer, volume = _perfect(gt, chans=8)
    head = _head(merge_mode='joint')
    [pred] = head(dict(layers=[layer]), volume)
    out = head.merge_logits(
        layer['inst_cls_logits'][0],
        head_mask_logits(layer['inst_mask_embed'][0], volume[0]),
        layer['sem_cls_logits'][0],
        head_mask_logits(layer['sem_mask_embed'][0], volume[0]),
        return_details=True,
    )
    assert torch.equal(out['pano_sem'], pred['pano_sem']) and torch.equal(out['pano_inst'], pred['pano_inst'])
    assert out['details']['dominant_index'].shape == GRID


def head_mask_logits(embed: torch.Tensor, volume: torch.Tensor) -> torch.Tensor:
    """(Q, C) embeddings . (C, X, Y, Z) volume -> (Q, X, Y, Z) mask logits."""
    return torch.einsum('qc,cxyz->qxyz', embed, volume)


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match='score_thr must be a probability'):
        _head(score_thr=1.5)
    with pytest.raises(ValueError, match='overlap_thr must be a probability'):
        _head(overlap_thr=-0.1)
    with pytest.raises(ValueError, match='sem_score_thr must be a probability'):
        _head(sem_score_thr=2.0)
    with pytest.raises(ValueError, match='chunk_voxels'):
        _head(chunk_voxels=0)
    with pytest.raises(ValueError, match='disjoint'):
        MODELS.build(
            dict(type='LaGSPanopticFusionHead', thing_classes=(1, 2), stuff_classes=(2,), free_label=17)
        )
    layer, volume = _perfect(scene_gt(), chans=8)
    with pytest.raises(ValueError, match='fusion head 2 thing'):
        MODELS.build(
            dict(type='LaGSPanopticFusionHead', thing_classes=(1, 2), stuff_classes=STUFF, free_label=17)
        )(dict(layers=[layer]), volume)
    with pytest.raises(ValueError, match=r'inst_probs\[0\] has shape'):
        _head()(dict(layers=[layer]), volume, inst_probs=[torch.zeros(2, 10)])
