"""Unit tests of the released tracking head pieces (parity: tests/parity/test_tracking_head.py)."""

import pytest
import torch

from lags.models.decoders import LaGSDeformableAttention3D, LaGSDualStreamTrackingHead, TrackOccDecoderLayer

#: The released box code's range (model.box_range in the paper configs).
BOX_RANGE = (-51.2, -51.2, -1.0, 51.2, 51.2, 5.4)


def test_head_rejects_bad_volume():
    head = LaGSDualStreamTrackingHead(
        BOX_RANGE, num_instance_queries=2, num_semantic_queries=2, num_layers=1
    ).eval()
    with pytest.raises(ValueError, match='volume must be'):
        head(
            img_feats=torch.zeros(1, 1, 256, 2, 2),
            volume=torch.zeros(1, 8, 2, 2, 2),
            img2lidar=torch.eye(4).expand(1, 1, 4, 4),
            img_shape=(8, 8),
            keypoint_feats=torch.zeros(1, 1, 256),
            keypoint_coords01=torch.zeros(1, 1, 3),
        )


def test_f1_has_zero_instance_features():
    head = LaGSDualStreamTrackingHead(BOX_RANGE, num_instance_queries=3, learned_query_feats=False)
    feats, pos, ref = head.initial_instance_queries()
    assert head.inst_content is None and torch.equal(feats, torch.zeros(3, 256))
    assert pos.shape == (3, 256) and ref.shape == (3, 3)


def test_layer_rejects_unknown_order():
    with pytest.raises(ValueError, match='op_order'):
        TrackOccDecoderLayer(op_order='nope')


def test_project_before_sampling_matches_after_without_bias():
    torch.manual_seed(0)
    a = LaGSDeformableAttention3D(16, 2, 2).double()
    b = LaGSDeformableAttention3D(16, 2, 2, value_proj_bias=True).double()
    b.load_state_dict({**a.state_dict(), 'value_proj.bias': torch.zeros(16, dtype=torch.float64)})
    q, ref, vol = (
        torch.randn(1, 5, 16).double(),
        torch.rand(1, 5, 3).double(),
        torch.randn(1, 16, 3, 4, 5).double(),
    )
    torch.testing.assert_close(a(q, ref, vol), b(q, ref, vol))


def _released_decoder(**kw):
    from mmdet3d.registry import MODELS

    from .conftest import tiny_decoder_cfg

    cfg = tiny_decoder_cfg(semantic_classes=tuple(range(18)), released_head=dict(**kw), box_range=BOX_RANGE)
    dec = MODELS.build(cfg)
    dec.init_weights()
    return dec.eval()


def _decoder_inputs(bsz=1, ncam=2, chans=32):
    from .conftest import GRID, make_lidar2img

    torch.manual_seed(0)
    means = torch.rand(bsz, 5, 3) * torch.tensor([80.0, 80.0, 6.4]) + torch.tensor([-40.0, -40.0, -1.0])
    return dict(
        volume=torch.randn(bsz, chans, *GRID),
        img_feats=[torch.randn(bsz, ncam, chans, 4, 6)],
        lidar2img=make_lidar2img(bsz, ncam),
        img_shape=(32, 48),
        gauss_feats=torch.randn(bsz, 5, chans),
        gauss_means=means,
    )


def test_track_occ_decoder_released_interface():
    dec = _released_decoder(learned_query_feats=False)
    assert dec.semantic_classes == tuple(range(18))
    assert sum(p.numel() for p in dec.parameters()) == sum(p.numel() for p in dec.head.parameters())
    inp = _decoder_inputs()
    out = dec(**inp)
    assert len(out['layers']) == 2 and out['num_track_queries'] == 0
    last = out['layers'][-1]
    assert last['inst_cls_logits'].shape == (1, 6, 10) and last['sem_cls_logits'].shape == (1, 4, 18)
    assert last['inst_boxes'].shape == (1, 6, 10) and last['sem_mask_embed'].shape == (1, 4, 32)
    # The centre of the box code is the refined reference point (over the grid, as the tracks keep it).
    torch.testing.assert_close(dec.grid.normalise(last['inst_boxes'][..., :3]), out['inst_ref_points'])
    tracked = dec(
        **inp, track_queries=out['inst_queries'][:, :2], track_ref_points=out['inst_ref_points'][:, :2]
    )
    assert tracked['num_track_queries'] == 2 and tracked['layers'][-1]['inst_boxes'].shape == (1, 8, 10)


def test_track_occ_decoder_released_rejects_missing_gaussians():
    dec = _released_decoder()
    inp = _decoder_inputs()
    inp.pop('gauss_feats')
    with pytest.raises(ValueError, match='coarse Gaussians'):
        dec(**inp)


def test_released_init_weights():
    head = LaGSDualStreamTrackingHead(BOX_RANGE, num_instance_queries=4, num_semantic_queries=3, num_layers=1)
    head.init_weights()
    assert torch.equal(head.inst_content.weight, torch.zeros(4, 256))
    assert (head.inst_ref.weight >= 0).all() and (head.inst_ref.weight <= 1).all()
    torch.testing.assert_close(head.inst_cls_head[-1].bias, torch.full((10,), -4.59511985013459))
    assert torch.equal(head.sem_layers[0].voxel_attn.sampling_offsets.bias, torch.zeros(64 * 3 // 2))
