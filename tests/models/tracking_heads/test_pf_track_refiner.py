"""PFTrackRefiner, the released ST-Refiner (small sizes; the released numbers are checked in
tests/parity/test_st_reasoner.py): the reasoning on tensors (shapes, masking, pass-through rows, bad
inputs, the released box code), the track-instance interface (history roll, reference-point frames,
switch-off, permutation equivariance, gradients, the tracker's coasting) and the refiner loss on its
outputs."""

from __future__ import annotations

import math

import pytest
import torch
from mmdet3d.registry import MODELS

from lags.models.trackers import LaGSRuntimeTracker, LaGSTrackFrame
from lags.models.tracking_heads import time_stamp_encoding
from lags.structures import GridSpec, LaGSTrackInstances
from tests.structures._tracks import EMBED, LO, NUM_CLASSES, OCC_RANGE, SIZE

GRID = GridSpec(OCC_RANGE, (0.4, 0.4, 0.4))
#: The released box code's range (model.box_range in the paper configs).
BOX_RANGE = (-51.2, -51.2, -1.0, 51.2, 51.2, 5.4)
Q, H, F = 5, 3, 4


def _refiner(**kw):
    cfg = dict(
        type='PFTrackRefiner',
        grid=GRID,
        pc_range=BOX_RANGE,
        embed_dims=EMBED,
        num_heads=2,
        ffn_dims=16,
        num_history=H,
        num_future=F,
        num_classes=NUM_CLASSES,
        dropout=0.0,
    )
    cfg.update(kw)
    torch.manual_seed(0)
    model = MODELS.build(cfg)
    model.init_weights()
    return model.double().eval()


def _inputs(seed: int = 0, num: int = Q):
    """Tensor inputs of ``reason``: track 0 a fresh detection, track 1 with one empty slot."""
    g = torch.Generator().manual_seed(seed)

    def rnd(*shape):
        return torch.randn(*shape, generator=g, dtype=torch.float64)

    pad = torch.zeros(num, H, dtype=torch.bool)
    pad[0, :-1] = True
    pad[1, 0] = True
    return dict(
        query=rnd(num, EMBED),
        query_pos=rnd(num, EMBED),
        ref_points=torch.rand(num, 3, generator=g, dtype=torch.float64) * 0.8 + 0.1,
        memory=rnd(num, H, EMBED),
        memory_pad=pad,
    )


def _instances(seed: int = 0, num: int = Q) -> LaGSTrackInstances:
    """Decoded queries with histories: query 0 a fresh detection, query 1 with one frame of history."""
    g = torch.Generator().manual_seed(seed)

    def rnd(*shape):
        return torch.randn(*shape, generator=g, dtype=torch.float64)

    boxes = torch.cat([rnd(num, 3) * 10, rnd(num, 3).abs() + 1, rnd(num, 3)], 1)
    hist_boxes = torch.cat([rnd(num, H, 3) * 10, rnd(num, H, 3).abs() + 1, rnd(num, H, 3)], 2)
    inst = LaGSTrackInstances.from_detections(
        rnd(num, EMBED), (boxes[:, :3] - LO) / SIZE, boxes, rnd(num, NUM_CLASSES), H, F
    )
    valid = torch.ones(num, H, dtype=torch.bool)
    valid[0] = False
    valid[1, 0] = False
    return inst.replace(hist_query=rnd(num, H, EMBED), hist_boxes=hist_boxes, hist_valid=valid)


def _pos(num: int = Q, seed: int = 1) -> torch.Tensor:
    return torch.randn(num, EMBED, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


# ----------------------------------------------------------------------------- reasoning on tensors
def test_reason_output_shapes():
    model = _refiner()
    with torch.no_grad():
        out = model.reason(**_inputs())
    assert out.history_time_pos.shape == (Q, H, EMBED)
    assert out.temporal.shape == (Q, 1, EMBED) and out.spatial.shape == (1, Q, EMBED)
    assert out.query.shape == (Q, EMBED) and out.memory.shape == (Q, H, EMBED)
    assert out.cls_logits.shape == (Q, NUM_CLASSES) and out.box_code.shape == (Q, 10)
    assert out.future_query.shape == (Q, F, EMBED) and out.motion.shape == (Q, F, 3)
    torch.testing.assert_close(out.scores, out.cls_logits.sigmoid().amax(-1))
    assert ((out.ref_points > 0) & (out.ref_points < 1)).all()
    # centre entries of the code are the reference points in metres over pc_range
    rng = torch.tensor(model.pc_range, dtype=torch.float64)
    torch.testing.assert_close(out.box_code[:, [0, 1, 4]], rng[:3] + out.ref_points * (rng[3:] - rng[:3]))
    torch.testing.assert_close(out.memory[:, -1], out.query)
    torch.testing.assert_close(out.memory[:, :-1], _inputs()['memory'][:, :-1])


def test_cross_attention_ignores_empty_slots():
    model = _refiner()
    inputs = _inputs()
    changed = {k: v.clone() for k, v in inputs.items()}
    changed['memory'][0, :-1] += 100.0  # empty slots of track 0
    with torch.no_grad():
        a, b = model.reason(**inputs), model.reason(**changed)
    torch.testing.assert_close(a.query, b.query)
    torch.testing.assert_close(a.motion, b.motion)


def test_rows_without_a_current_slot_pass_through():
    model = _refiner()
    inputs = _inputs()
    inputs['memory_pad'][2] = True
    logits = torch.randn(Q, NUM_CLASSES, dtype=torch.float64)
    code = torch.randn(Q, 10, dtype=torch.float64)
    with torch.no_grad():
        out = model.reason(**inputs, cls_logits=logits, box_code=code)
    assert out.refined.tolist() == [True, True, False, True, True]
    assert out.temporal.shape == (Q - 1, 1, EMBED)
    torch.testing.assert_close(out.query[2], inputs['query'][2])
    torch.testing.assert_close(out.cls_logits[2], logits[2])
    torch.testing.assert_close(out.box_code[2], code[2])
    torch.testing.assert_close(out.ref_points[2], inputs['ref_points'][2])


def test_reason_rejects_bad_shapes_and_sizes():
    model = _refiner()
    inputs = _inputs()
    with pytest.raises(ValueError, match=r'memory \(N, 3, C\)'):
        model.reason(**dict(inputs, memory=inputs['memory'][:, :2]))
    with pytest.raises(ValueError, match='query_pos, the decoder.s query positional embedding, must match'):
        model.reason(**dict(inputs, query_pos=inputs['query_pos'][:2]))
    with pytest.raises(ValueError, match='num_history >= 2'):
        _refiner(num_history=1)
    with pytest.raises(ValueError, match='needs pc_range.*model.box_range'):
        _refiner(pc_range=None)


def test_time_stamp_encoding():
    like = torch.zeros(1, dtype=torch.float64)
    enc = time_stamp_encoding(3, 8, like)
    assert enc.shape == (3, 8) and enc.dtype == torch.float64
    # stamp 0: sin 0, cos 1 interleaved; stamp 1 (last), first pair: sin / cos of 2 pi
    torch.testing.assert_close(enc[0], torch.tensor([0.0, 1.0] * 4, dtype=torch.float64))
    torch.testing.assert_close(enc[2, :2], torch.tensor([0.0, 1.0], dtype=torch.float64), atol=1e-6, rtol=0)
    torch.testing.assert_close(
        enc[1, 0], torch.tensor(math.sin(math.pi), dtype=torch.float64), atol=1e-6, rtol=0
    )
    assert time_stamp_encoding(11, 8, like).shape == (11, 8)
    with pytest.raises(ValueError, match='num_steps >= 2'):
        time_stamp_encoding(1, 8, like)


def test_parameters_are_the_released_blocks_under_reasoner():
    model = _refiner()
    parts = {k.split('.')[1] for k in model.state_dict()}
    assert {k.split('.')[0] for k in model.state_dict()} == {'reasoner'}
    assert parts == {
        'history_temporal',
        'history_spatial',
        'future_temporal',
        'cls_branch',
        'box_branch',
        'motion_branch',
        'time_mlp',
    }
    # the released initialisation: Xavier matrices, zero biases (every Linear)
    for name, p in model.named_parameters():
        if name.endswith('.bias') and ('branch' in name or 'time_mlp' in name or 'ffn' in name):
            assert not p.any(), name


# ----------------------------------------------------------------------------- track instances
def test_output_shapes_and_refined_fields():
    model = _refiner()
    inst = _instances()
    with torch.no_grad():
        out = model(inst, _pos())
    assert out.query.shape == (Q, EMBED) and out.cls_logits.shape == (Q, NUM_CLASSES)
    assert out.boxes.shape == (Q, 9) and out.future_motion.shape == (Q, F, 3)
    assert out.future_valid.all()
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
        out = model(inst, _pos())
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
    inst, pos = _instances(), _pos()
    with torch.no_grad():
        base = model(inst, pos)
        # Slot 1 of track 0 is empty (and stays in the memory after the roll): changing it is ignored.
        hq = inst.hist_query.clone()
        hq[0, 1] += 5.0
        same = model(inst.replace(hist_query=hq), pos)
        # Slot 1 of track 2 is a real past frame: changing it changes that track.
        hq = inst.hist_query.clone()
        hq[2, 1] += 5.0
        diff = model(inst.replace(hist_query=hq), pos)
    torch.testing.assert_close(same.query, base.query)
    assert not torch.allclose(diff.query[2], base.query[2])


def test_grid_is_required_and_normalises_the_refined_reference_points():
    with pytest.raises(TypeError, match='grid'):
        MODELS.build(dict(type='PFTrackRefiner', pc_range=BOX_RANGE, embed_dims=EMBED, num_heads=2))
    model = _refiner()
    assert model.grid == GRID
    with torch.no_grad():
        out = model(_instances(), _pos())
    # ref_points = (centre - min) / (max - min), the range in the queries' dtype (float64 here)
    lo = torch.tensor(GRID.min, dtype=torch.float64)
    expected = (out.boxes[:, :3] - lo) / (torch.tensor(GRID.max, dtype=torch.float64) - lo)
    assert torch.equal(out.ref_points, expected)


def test_query_pos_is_required_with_the_queries_shape():
    model = _refiner()
    inst = _instances()
    with pytest.raises(ValueError, match='needs query_pos'):
        model(inst, None)
    with pytest.raises(ValueError, match=r'needs query_pos.*\(5, 8\); got \(4, 8\)'):
        model(inst, _pos(Q - 1))
    with torch.no_grad():
        changed = model(inst, _pos() + torch.randn(Q, EMBED, dtype=torch.float64))
    assert not torch.allclose(changed.query, model(inst, _pos()).query)


def test_switched_off_returns_its_input():
    model = _refiner(enabled=False, pc_range=None)  # no box range needed: nothing is built
    assert len(list(model.parameters())) == 0
    inst = _instances()
    assert model(inst, _pos()) is inst
    with pytest.raises(RuntimeError, match='enabled=False'):
        model.reason(**_inputs())


def test_empty_input_and_size_mismatch():
    model = _refiner()
    empty = LaGSTrackInstances.empty(EMBED, NUM_CLASSES, H, F, dtype=torch.float64)
    assert model(empty, _pos(0)) is empty
    wrong = LaGSTrackInstances.empty(EMBED + 2, NUM_CLASSES, H, F, dtype=torch.float64)
    with pytest.raises(ValueError, match=r'\(C, K, H, F\)'):
        model(wrong, _pos(0))


def test_equivariant_to_a_permutation_of_tracks():
    model = _refiner()
    inst, pos = _instances(), _pos()
    perm = torch.tensor([3, 0, 4, 1, 2])
    with torch.no_grad():
        out = model(inst, pos)
        out_p = model(inst[perm], pos[perm])
    for name, value in out[perm].fields().items():
        torch.testing.assert_close(getattr(out_p, name), value, msg=name)


def test_gradients_reach_every_refiner_parameter():
    model = _refiner().train()
    with torch.no_grad():  # non-zero biases: a structural check, not one of the zero-bias initialisation
        for name, p in model.named_parameters():
            if name.endswith('bias'):
                p.uniform_(-0.5, 0.5)
    out = model(_instances(), _pos())
    loss = out.query.sum() + out.cls_logits.sum() + out.boxes.pow(2).sum() + out.future_motion.pow(2).sum()
    loss.backward()
    # The future queries start at zero (as released): the first future self-attention's values are
    # all its value bias, so its attention weights, hence its packed q/k/v matrix, get no gradient.
    dead = 'reasoner.future_temporal.0.self_attn.attn.in_proj_weight'
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        if name == dead:
            assert p.grad.abs().max() < 1e-12, name  # rounding only
        else:
            assert p.grad.abs().sum() > 0, name


def test_future_reasoning_moves_an_unrecorded_track_by_the_predicted_step():
    model = _refiner()
    tracker = LaGSRuntimeTracker(grid=GRID, birth_score_thr=0.0, record_score_thr=0.0)
    eye = torch.eye(4, dtype=torch.float64)
    tracker.propagate(eye, 0.0, sequence_start=True)
    dets = _instances(num=2)
    with torch.no_grad():
        refined = model(dets, _pos(2))
    tracker.update(LaGSTrackFrame(dets, dets, refined))  # both recorded and born (thresholds 0)
    step0, step1 = refined.future_motion[:, 0, :2], refined.future_motion[:, 1, :2]

    tracks = tracker.propagate(eye, 0.5)
    moved = LO + tracks.ref_points * SIZE
    start = LO + refined.ref_points * SIZE
    torch.testing.assert_close(moved[:, :2], start[:, :2] + step0)
    torch.testing.assert_close(moved[:, 2], start[:, 2])  # the tracker moves tracks horizontally

    # This frame neither track is recorded (refined score 0.1 < 0.4): they keep the predicted
    # position, and the next propagation moves them by the second predicted step of the earlier frame.
    tracker.record_score_thr = 0.4
    with torch.no_grad():
        frame = model(tracks, _pos(2, seed=2))
    frame = frame.replace(scores=torch.full((2,), 0.1, dtype=torch.float64))
    tracker.update(LaGSTrackFrame(tracks, tracks, frame))
    tracks = tracker.propagate(eye, 1.0)
    torch.testing.assert_close((LO + tracks.ref_points * SIZE)[:, :2], start[:, :2] + step0 + step1)


@pytest.mark.full_size
def test_paper_size_refiner_runs():
    torch.manual_seed(0)
    # C 256, H 3, F 8, 2 + 2 layers, FFN 1024 (the module defaults are the release's)
    model = MODELS.build(dict(type='PFTrackRefiner', grid=GRID, pc_range=BOX_RANGE)).eval()
    num = 500 + 20  # detection queries plus some tracks
    boxes = torch.cat([torch.randn(num, 3) * 10, torch.rand(num, 3) + 1, torch.randn(num, 3)], 1)
    inst = LaGSTrackInstances.from_detections(
        torch.randn(num, 256), (boxes[:, :3] - LO.float()) / SIZE.float(), boxes, torch.randn(num, 10)
    )
    with torch.no_grad():
        out = model(inst, torch.randn(num, 256))
    assert out.future_motion.shape == (num, 8, 3) and out.hist_query.shape == (num, 3, 256)
    assert torch.isfinite(out.query).all() and torch.isfinite(out.boxes).all()


# ----------------------------------------------------------------------------- the refiner loss on it
def _loss(**kw):
    return MODELS.build(
        dict(
            type='PFTrackRefinerLoss',
            thing_classes=list(range(NUM_CLASSES)),
            cls_loss=dict(type='mmdet.FocalLoss', use_sigmoid=True, loss_weight=2.0),
            box_loss=dict(type='mmdet.L1Loss', loss_weight=0.25),
            traj_loss=dict(type='mmdet.L1Loss', loss_weight=0.5),
            **kw,
        )
    )


def test_refiner_loss_reaches_the_future_and_refinement():
    model = _refiner().train()
    inst = _instances()
    out = model(inst, _pos())
    labels = torch.tensor([0, 1, 2, NUM_CLASSES, 0])
    losses = _loss().loss_by_targets(
        out.cls_logits,
        out.boxes,
        out.future_motion[..., :2],
        labels,
        inst.boxes,
        torch.ones(Q, F, 2, dtype=torch.float64),
        torch.ones(Q, F, dtype=torch.bool),
    )
    sum(losses.values()).backward()
    grads = {n: p.grad for n, p in model.named_parameters()}
    for branch in (
        'motion_branch',
        'cls_branch',
        'box_branch',
        'future_temporal',
        'history_spatial',
        'time_mlp',
    ):
        assert any(g is not None and g.abs().sum() > 0 for n, g in grads.items() if f'.{branch}.' in n), (
            branch
        )


def test_trajectory_normalizer_all_values():
    """The released training averages the masked L1 over every predicted value (Q x F x 2)."""
    motion = torch.randn(Q, F, 2, dtype=torch.float64)
    gt = torch.randn(Q, F, 2, dtype=torch.float64)
    valid = torch.rand(Q, F) > 0.4
    labels = torch.tensor([0, 1, NUM_CLASSES, 2, 0])
    args = (torch.zeros(Q, NUM_CLASSES, dtype=torch.float64), torch.ones(Q, 9, dtype=torch.float64))
    rest = (labels, torch.ones(Q, 9, dtype=torch.float64), gt, valid)
    ok = (valid & (labels < NUM_CLASSES)[:, None])[..., None]
    masked = ((motion - gt).abs() * ok).sum()
    released = _loss(traj_normalizer='all_values').loss_by_targets(*args, motion, *rest)['loss_traj']
    torch.testing.assert_close(released, 0.5 * masked / motion.numel())
    default = _loss().loss_by_targets(*args, motion, *rest)['loss_traj']
    torch.testing.assert_close(default, 0.5 * masked / ok.sum())
    with pytest.raises(ValueError, match='traj_normalizer'):
        _loss(traj_normalizer='mean')


def test_identity_start_starts_as_the_identity_on_the_decoder_outputs():
    released, fresh = _refiner(), _refiner(identity_start=True)
    # the same parameters (keys and shapes): only how the class branch's output is used differs
    assert {k: v.shape for k, v in released.state_dict().items()} == {
        k: v.shape for k, v in fresh.state_dict().items()
    }
    inst = _instances()
    with torch.no_grad():
        out = fresh(inst, _pos())
        assert torch.equal(out.cls_logits, inst.cls_logits)  # zero last layer: exactly the input
        torch.testing.assert_close(out.scores, inst.cls_logits.sigmoid().amax(-1))
        # no reference point moved inside the box range (up to the logit round trip; outside it the
        # release's clamp of the reference logit applies), no motion predicted
        lo, size = (torch.tensor(v, dtype=torch.float64) for v in (GRID.min, GRID.size))
        inside = ((fresh.box_coder.normalise(lo + inst.ref_points * size) - 0.5).abs() < 0.49).all(-1)
        assert inside.any()
        torch.testing.assert_close(out.ref_points[inside], inst.ref_points[inside], rtol=0, atol=1e-5)
        assert torch.equal(out.future_motion, torch.zeros_like(out.future_motion))
        rel = released(inst, _pos())
        assert not torch.equal(rel.cls_logits, inst.cls_logits)
        assert (rel.ref_points - inst.ref_points).abs().max() > 1e-3
        assert rel.future_motion.abs().max() > 1e-3
        # a trained class branch adds its output to the decoder's logits
        last = fresh.reasoner['cls_branch'][-1]
        last.bias.fill_(0.5)
        torch.testing.assert_close(fresh(inst, _pos()).cls_logits, inst.cls_logits + 0.5)
