"""PFTrackRefiner: shapes, history roll, masking, switch-off, permutation equivariance, gradients."""

from __future__ import annotations

import pytest
import torch
from mmdet3d.registry import MODELS

from lags.models.trackers import LaGSRuntimeTracker, LaGSTrackFrame
from lags.structures import GridSpec, LaGSTrackInstances
from tests.structures._tracks import EMBED, LO, NUM_CLASSES, OCC_RANGE, SIZE

GRID = GridSpec(OCC_RANGE, (0.4, 0.4, 0.4))

Q, H, F = 5, 3, 8


def _refiner(**kw):
    cfg = dict(
        type='PFTrackRefiner',
        embed_dims=EMBED,
        num_heads=2,
        ffn_dims=16,
        num_history=H,
        num_future=F,
        num_classes=NUM_CLASSES,
        grid=GRID,
        pos_num_feats=4,
        dropout=0.0,
    )
    cfg.update(kw)
    torch.manual_seed(0)
    model = MODELS.build(cfg).double()
    model.eval()
    return model


def _instances(seed: int = 0, num: int = Q) -> LaGSTrackInstances:
    g = torch.Generator().manual_seed(seed)

    def rnd(*shape):
        return torch.randn(*shape, generator=g, dtype=torch.float64)

    boxes = torch.cat([rnd(num, 3) * 10, rnd(num, 3).abs() + 1, rnd(num, 3)], 1)
    hist_boxes = torch.cat([rnd(num, H, 3) * 10, rnd(num, H, 3).abs() + 1, rnd(num, H, 3)], 2)
    inst = LaGSTrackInstances.from_detections(
        rnd(num, EMBED), (boxes[:, :3] - LO) / SIZE, boxes, rnd(num, NUM_CLASSES)
    )
    valid = torch.ones(num, H, dtype=torch.bool)
    valid[0] = False  # a fresh detection
    valid[1, 0] = False  # a track with one frame of history
    return inst.replace(hist_query=rnd(num, H, EMBED), hist_boxes=hist_boxes, hist_valid=valid)


def test_output_shapes_and_refined_fields():
    model = _refiner()
    inst = _instances()
    with torch.no_grad():
        out = model(inst)
    assert out.query.shape == (Q, EMBED) and out.cls_logits.shape == (Q, NUM_CLASSES)
    assert out.boxes.shape == (Q, 9) and out.future_motion.shape == (Q, F, 3)
    assert out.future_valid.all()
    assert (out.future_motion[..., 2] == 0).all()  # this design predicts xy only
    torch.testing.assert_close(out.scores, out.cls_logits.sigmoid().amax(-1))
    torch.testing.assert_close(LO + out.ref_points * SIZE, out.boxes[:, :3])
    assert not torch.allclose(out.query, inst.query) and not torch.allclose(out.boxes, inst.boxes)
    assert (out.boxes[:, 3:6] > 0).all()  # sizes decoded through exp
    assert out.ids.tolist() == inst.ids.tolist()


def test_history_buffer_rolls_and_keeps_the_refined_embedding():
    """As PF-Track's frame_shift: the decoded (head) outputs enter the history, the refined embedding
    replaces the decoded one in the newest slot."""
    model = _refiner()
    inst = _instances()
    with torch.no_grad():
        out = model(inst)
    torch.testing.assert_close(out.hist_query[:, :-1], inst.hist_query[:, 1:])
    torch.testing.assert_close(out.hist_query[:, -1], out.query)
    torch.testing.assert_close(out.hist_boxes[:, :-1], inst.hist_boxes[:, 1:])
    torch.testing.assert_close(out.hist_boxes[:, -1], inst.boxes)
    torch.testing.assert_close(out.hist_ref_points[:, -1], inst.ref_points)
    torch.testing.assert_close(out.hist_cls_logits[:, -1], inst.cls_logits)
    torch.testing.assert_close(out.hist_scores[:, -1], inst.scores)
    assert out.hist_valid[:, :-1].tolist() == inst.hist_valid[:, 1:].tolist()
    assert out.hist_valid[:, -1].all()


def test_memory_is_read_only_where_valid():
    model = _refiner()
    inst = _instances()
    with torch.no_grad():
        base = model(inst)
        # Slot 1 of track 0 is empty (and stays in the memory after the roll): changing it is ignored.
        hq = inst.hist_query.clone()
        hq[0, 1] += 5.0
        same = model(inst.replace(hist_query=hq))
        # Slot 1 of track 2 is a real past frame: changing it changes that track.
        hq = inst.hist_query.clone()
        hq[2, 1] += 5.0
        diff = model(inst.replace(hist_query=hq))
    torch.testing.assert_close(same.query, base.query)
    assert not torch.allclose(diff.query[2], base.query[2])


def test_grid_is_required_and_normalises_the_refined_reference_points():
    with pytest.raises(TypeError, match='grid'):
        MODELS.build(dict(type='PFTrackRefiner', embed_dims=EMBED, num_heads=2))
    model = _refiner()
    assert model.grid == GRID
    with torch.no_grad():
        out = model(_instances())
    # ref_points = (centre - min) / (max - min) with the range taken in float32 (as the float32
    # model's buffers held it) and cast to the boxes' float64.
    lo32 = torch.tensor(GRID.min, dtype=torch.float32)
    size32 = torch.tensor(GRID.max, dtype=torch.float32) - lo32
    expected = (out.boxes[:, :3] - lo32.double()) / size32.double()
    assert torch.equal(out.ref_points, expected)


def test_switched_off_returns_its_input():
    model = _refiner(enabled=False)
    assert len(list(model.parameters())) == 0
    inst = _instances()
    out = model(inst)
    for name, value in inst.fields().items():
        assert torch.equal(getattr(out, name), value), name


def test_equivariant_to_a_permutation_of_tracks():
    model = _refiner()
    inst = _instances()
    perm = torch.tensor([3, 0, 4, 1, 2])
    with torch.no_grad():
        out = model(inst)
        out_p = model(inst[perm])
    for name, value in out[perm].fields().items():
        torch.testing.assert_close(getattr(out_p, name), value, msg=name)


def test_gradients_reach_every_refiner_parameter():
    model = _refiner()
    model.init_weights()
    model.train()
    inst = _instances()
    out = model(inst)
    loss = out.query.sum() + out.cls_logits.sum() + out.boxes.pow(2).sum() + out.future_motion.pow(2).sum()
    loss.backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name


def test_size_mismatch_and_empty_input():
    model = _refiner()
    wrong = LaGSTrackInstances.empty(EMBED + 2, NUM_CLASSES, H, F, dtype=torch.float64)
    with pytest.raises(ValueError, match=r'\(C, K, H, F\)'):
        model(wrong)
    empty = LaGSTrackInstances.empty(EMBED, NUM_CLASSES, H, F, dtype=torch.float64)
    assert len(model(empty)) == 0
    with pytest.raises(ValueError, match='num_history'):
        _refiner(num_history=0)


def test_future_reasoning_moves_an_unrecorded_track_by_the_predicted_step():
    model = _refiner()
    tracker = LaGSRuntimeTracker(grid=GRID, birth_score_thr=0.0, record_score_thr=0.0)
    eye = torch.eye(4, dtype=torch.float64)
    tracker.propagate(eye, 0.0, sequence_start=True)
    dets = _instances(num=2)
    with torch.no_grad():
        refined = model(dets)
    tracker.update(LaGSTrackFrame(dets, dets, refined))  # both recorded and born (thresholds 0)
    step0, step1 = refined.future_motion[:, 0, :2], refined.future_motion[:, 1, :2]

    tracks = tracker.propagate(eye, 0.5)
    moved = LO + tracks.ref_points * SIZE
    start = LO + refined.ref_points * SIZE
    torch.testing.assert_close(moved[:, :2], start[:, :2] + step0)
    torch.testing.assert_close(moved[:, 2], start[:, 2])

    # This frame neither track is recorded (refined score 0.1 < 0.4): they keep the predicted
    # position, and the next propagation moves them by the second predicted step of the earlier frame.
    tracker.record_score_thr = 0.4
    with torch.no_grad():
        frame = model(tracks)
    frame = frame.replace(scores=torch.full((2,), 0.1, dtype=torch.float64))
    tracker.update(LaGSTrackFrame(tracks, tracks, frame))
    tracks = tracker.propagate(eye, 1.0)
    torch.testing.assert_close((LO + tracks.ref_points * SIZE)[:, :2], start[:, :2] + step0 + step1)


@pytest.mark.full_size
def test_paper_size_refiner_runs():
    torch.manual_seed(0)
    model = MODELS.build(dict(type='PFTrackRefiner', grid=GRID)).eval()  # C 256, H 3, F 8, 2 + 2 layers
    num = 500 + 20  # detection queries plus some tracks
    boxes = torch.cat([torch.randn(num, 3) * 10, torch.rand(num, 3) + 1, torch.randn(num, 3)], 1)
    inst = LaGSTrackInstances.from_detections(
        torch.randn(num, 256), (boxes[:, :3] - LO.float()) / SIZE.float(), boxes, torch.randn(num, 10)
    )
    with torch.no_grad():
        out = model(inst)
    assert out.future_motion.shape == (num, 8, 3) and out.hist_query.shape == (num, 3, 256)
    assert torch.isfinite(out.query).all() and torch.isfinite(out.boxes).all()


def test_a_fresh_refiner_keeps_the_decoded_class_scores():
    """The class head is a zero-initialised residual: before training, refining changes no score
    (the tracker's record / birth thresholds then act on the decoder's scores from the first
    iteration)."""
    refiner = _refiner()
    refiner.init_weights()
    inst = _instances(3)
    out = refiner(inst)
    torch.testing.assert_close(out.cls_logits, inst.cls_logits)
    with torch.no_grad():
        refiner.cls_head.bias.fill_(0.5)
    torch.testing.assert_close(refiner(inst).cls_logits, inst.cls_logits + 0.5)
