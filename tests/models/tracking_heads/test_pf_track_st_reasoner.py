"""PFTrackSTReasoner / PFTrackRefiner(variant='released'): shapes, masking, pass-through rows,
bad inputs, the released box code and the refiner loss on its future motion (small sizes; the
released numbers are checked in tests/parity/test_st_reasoner.py)."""

from __future__ import annotations

import math

import pytest
import torch
from mmdet3d.registry import MODELS

from lags.models.tracking_heads import time_stamp_encoding
from lags.structures import GridSpec, LaGSTrackInstances
from tests.structures._tracks import EMBED, LO, NUM_CLASSES, OCC_RANGE, SIZE

GRID = GridSpec(OCC_RANGE, (0.4, 0.4, 0.4))
#: The released box code's range (model.box_range in the paper configs).
BOX_RANGE = (-51.2, -51.2, -1.0, 51.2, 51.2, 5.4)
Q, H, F = 5, 3, 4


def _reasoner(**kw):
    cfg = dict(
        type='PFTrackSTReasoner',
        pc_range=BOX_RANGE,
        embed_dims=EMBED,
        num_heads=2,
        ffn_dims=16,
        num_history=H,
        num_future=F,
        num_classes=NUM_CLASSES,
    )
    cfg.update(kw)
    torch.manual_seed(0)
    model = MODELS.build(cfg)
    model.init_weights()
    return model.double().eval()


def _refiner(**kw):
    cfg = dict(
        type='PFTrackRefiner',
        variant='released',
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
    g = torch.Generator().manual_seed(seed)

    def rnd(*shape):
        return torch.randn(*shape, generator=g, dtype=torch.float64)

    pad = torch.zeros(num, H, dtype=torch.bool)
    pad[0, :-1] = True  # a fresh detection: only the current slot
    pad[1, 0] = True
    return dict(
        query=rnd(num, EMBED),
        query_pos=rnd(num, EMBED),
        ref_points=torch.rand(num, 3, generator=g, dtype=torch.float64) * 0.8 + 0.1,
        memory=rnd(num, H, EMBED),
        memory_pad=pad,
    )


def _instances(seed: int = 0, num: int = Q) -> LaGSTrackInstances:
    g = torch.Generator().manual_seed(seed)

    def rnd(*shape):
        return torch.randn(*shape, generator=g, dtype=torch.float64)

    boxes = torch.cat([rnd(num, 3) * 10, rnd(num, 3).abs() + 1, rnd(num, 3)], 1)
    inst = LaGSTrackInstances.from_detections(
        rnd(num, EMBED), (boxes[:, :3] - LO) / SIZE, boxes, rnd(num, NUM_CLASSES), H, F
    )
    valid = torch.ones(num, H, dtype=torch.bool)
    valid[0] = False
    return inst.replace(hist_query=rnd(num, H, EMBED), hist_valid=valid)


def test_reasoner_output_shapes():
    model = _reasoner()
    with torch.no_grad():
        out = model(**_inputs())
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
    model = _reasoner()
    inputs = _inputs()
    changed = {k: v.clone() for k, v in inputs.items()}
    changed['memory'][0, :-1] += 100.0  # empty slots of track 0
    with torch.no_grad():
        a, b = model(**inputs), model(**changed)
    torch.testing.assert_close(a.query, b.query)
    torch.testing.assert_close(a.motion, b.motion)


def test_rows_without_a_current_slot_pass_through():
    model = _reasoner()
    inputs = _inputs()
    inputs['memory_pad'][2] = True
    logits = torch.randn(Q, NUM_CLASSES, dtype=torch.float64)
    code = torch.randn(Q, 10, dtype=torch.float64)
    with torch.no_grad():
        out = model(**inputs, cls_logits=logits, box_code=code)
    assert out.refined.tolist() == [True, True, False, True, True]
    assert out.temporal.shape == (Q - 1, 1, EMBED)
    torch.testing.assert_close(out.query[2], inputs['query'][2])
    torch.testing.assert_close(out.cls_logits[2], logits[2])
    torch.testing.assert_close(out.box_code[2], code[2])
    torch.testing.assert_close(out.ref_points[2], inputs['ref_points'][2])


def test_reasoner_rejects_bad_shapes():
    model = _reasoner()
    inputs = _inputs()
    with pytest.raises(ValueError, match=r'memory \(N, 3, C\)'):
        model(**dict(inputs, memory=inputs['memory'][:, :2]))
    with pytest.raises(ValueError, match='query_pos must match'):
        model(**dict(inputs, query_pos=inputs['query_pos'][:2]))
    with pytest.raises(ValueError, match='num_history >= 2'):
        _reasoner(num_history=1)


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


def test_released_refiner_requires_query_pos_and_rolls_history():
    model = _refiner()
    inst = _instances()
    with pytest.raises(ValueError, match='needs query_pos'):
        model(inst)
    pos = torch.randn(Q, EMBED, dtype=torch.float64)
    with torch.no_grad():
        out = model(inst, pos)
    assert out.hist_valid[:, -1].all() and out.hist_valid[:, :-1].tolist() == inst.hist_valid[:, 1:].tolist()
    torch.testing.assert_close(out.hist_query[:, :-1], inst.hist_query[:, 1:])
    torch.testing.assert_close(out.hist_query[:, -1], out.query)
    torch.testing.assert_close(out.hist_boxes[:, -1], inst.boxes)  # the decoded box (frame_shift)
    torch.testing.assert_close(LO + out.ref_points * SIZE, out.boxes[:, :3])
    assert out.future_motion.shape == (Q, F, 3) and out.future_valid.all()
    assert (out.boxes[:, 3:6] > 0).all()
    assert not hasattr(model, 'pos_mlp')  # only the released block
    assert sorted({k.split('.')[0] for k in model.state_dict()}) == ['reasoner']


def test_released_refiner_empty_and_disabled():
    empty = LaGSTrackInstances.empty(EMBED, NUM_CLASSES, H, F, dtype=torch.float64)
    assert _refiner()(empty) is empty
    off = _refiner(enabled=False)
    inst = _instances()
    assert off(inst) is inst
    with pytest.raises(ValueError, match='variant'):
        _refiner(variant='other')


def test_refiner_loss_reaches_the_released_future_and_refinement():
    model = _refiner().train()
    inst = _instances()
    out = model(inst, torch.randn(Q, EMBED, dtype=torch.float64))
    loss_fn = _loss()
    labels = torch.tensor([0, 1, 2, NUM_CLASSES, 0])
    losses = loss_fn.loss_by_targets(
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
