"""LaGSTrackInstances: construction defaults, shape checks, index / cat / to / detach."""

from __future__ import annotations

import pytest
import torch

from lags.structures import LaGSTrackInstances
from tests.structures._tracks import detections


def test_from_detections_defaults_and_scores():
    logits = torch.tensor([[0.0, -2.0], [1.0, 3.0], [-1.0, -4.0]])
    inst = LaGSTrackInstances.from_detections(
        torch.randn(3, 5), torch.rand(3, 3), torch.randn(3, 9), logits, num_history=4, num_future=6
    )
    assert (len(inst), inst.embed_dims, inst.num_classes, inst.num_history, inst.num_future) == (
        3,
        5,
        2,
        4,
        6,
    )
    assert inst.ids.tolist() == [-1, -1, -1] and inst.gt_ids.tolist() == [0, 0, 0]
    assert inst.age.tolist() == [0, 0, 0] and inst.misses.tolist() == [0, 0, 0]
    assert not inst.hist_valid.any() and not inst.future_valid.any()
    assert inst.hist_query.shape == (3, 4, 5) and inst.hist_boxes.shape == (3, 4, 9)
    assert inst.future_motion.shape == (3, 6, 3) and inst.future_ref_points.shape == (3, 6, 3)
    assert inst.future_boxes.shape == (3, 6, 9) and inst.hist_ref_points.shape == (3, 4, 3)
    assert inst.hist_cls_logits.shape == (3, 4, 2) and inst.hist_scores.shape == (3, 4)
    # max sigmoid per row: sigmoid(0), sigmoid(3), sigmoid(-1)
    expected = torch.sigmoid(torch.tensor([0.0, 3.0, -1.0]))
    torch.testing.assert_close(inst.scores, expected)


def test_shape_and_dtype_checks_name_the_field():
    inst = detections([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], [0.5, 0.6])
    with pytest.raises(ValueError, match='hist_query'):
        inst.replace(hist_query=torch.zeros(2, 3, inst.embed_dims + 1, dtype=torch.float64))
    with pytest.raises(ValueError, match='boxes'):
        inst.replace(boxes=torch.zeros(2, 7, dtype=torch.float64))
    with pytest.raises(ValueError, match='scores'):
        inst.replace(scores=torch.zeros(3, dtype=torch.float64))
    with pytest.raises(ValueError, match='ids must be int64'):
        inst.replace(ids=torch.zeros(2, dtype=torch.int32))
    with pytest.raises(ValueError, match='future_valid must be bool'):
        inst.replace(future_valid=torch.zeros(2, 8, dtype=torch.int64))
    with pytest.raises(KeyError, match='no field'):
        inst.replace(velocity=torch.zeros(2))


def test_index_select_and_cat_keep_rows_together():
    a = detections([[0.0, 0, 0], [1, 1, 1], [2, 2, 2]], [0.1, 0.2, 0.3], seed=1)
    a = a.replace(ids=torch.tensor([5, 6, 7]))
    b = detections([[9.0, 9, 9]], [0.9], seed=2)
    sel = a[torch.tensor([False, True, True])]
    assert sel.ids.tolist() == [6, 7]
    torch.testing.assert_close(sel.boxes[:, 0], torch.tensor([1.0, 2.0], dtype=torch.float64))
    torch.testing.assert_close(sel.query, a.query[1:])
    assert a[torch.tensor([2, 0])].ids.tolist() == [7, 5]
    assert a[1].ids.tolist() == [6] and a[-1].ids.tolist() == [7]
    assert a[1:].ids.tolist() == [6, 7]
    both = LaGSTrackInstances.cat([a, b])
    assert both.ids.tolist() == [5, 6, 7, -1]
    torch.testing.assert_close(both.query[3], b.query[0])
    torch.testing.assert_close(both.scores, torch.tensor([0.1, 0.2, 0.3, 0.9], dtype=torch.float64))
    with pytest.raises(IndexError):
        a[torch.tensor([True, False])]


def test_cat_rejects_mismatched_sizes():
    a = detections([[0.0, 0, 0]], [0.5])
    b = LaGSTrackInstances.empty(embed_dims=a.embed_dims + 1, num_classes=a.num_classes, dtype=torch.float64)
    with pytest.raises(ValueError, match=r'\(C, K, H, F\)'):
        LaGSTrackInstances.cat([a, b])
    empty = LaGSTrackInstances.empty(a.embed_dims, a.num_classes, dtype=torch.float64)
    assert len(empty) == 0 and len(LaGSTrackInstances.cat([empty, a])) == 1


def test_to_casts_only_floats_and_detach_cuts_graph():
    inst = detections([[0.0, 0, 0], [1, 1, 1]], [0.5, 0.6])
    q = inst.query.clone().requires_grad_(True)
    inst = inst.replace(query=q * 2.0)
    half = inst.to(dtype=torch.float32)
    assert half.query.dtype == torch.float32 and half.boxes.dtype == torch.float32
    assert half.ids.dtype == torch.int64 and half.hist_valid.dtype == torch.bool
    assert half.to(device='cpu').device.type == 'cpu'
    assert inst.query.requires_grad and not inst.detach().query.requires_grad
    c = inst.clone()
    c.boxes[0, 0] = 123.0
    assert inst.boxes[0, 0] != 123.0


def test_push_history_rolls_every_buffer_and_marks_the_newest_valid():
    inst = detections([[0.0, 0, 0], [1.0, 1, 1]], [0.5, 0.6], seed=1)
    inst = inst.replace(hist_valid=torch.tensor([[False, False, True], [False, True, True]]))
    cur = detections([[5.0, 0, 0], [6.0, 1, 1]], [0.7, 0.8], seed=2)
    out = inst.push_history(cur)
    assert out.hist_valid.tolist() == [[False, True, True], [True, True, True]]
    for name, new in (
        ('hist_query', cur.query),
        ('hist_ref_points', cur.ref_points),
        ('hist_boxes', cur.boxes),
        ('hist_cls_logits', cur.cls_logits),
        ('hist_scores', cur.scores),
    ):
        torch.testing.assert_close(getattr(out, name)[:, -1], new)
        torch.testing.assert_close(getattr(out, name)[:, :-1], getattr(inst, name)[:, 1:])
    torch.testing.assert_close(out.query, inst.query)  # only the buffers change
    with pytest.raises(ValueError, match='push_history'):
        inst.push_history(cur[0])
