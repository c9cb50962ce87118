"""Unit tests of the released tracking head and its layer (parity: tests/parity/test_tracking_head.py;
the decoder interface around it: ./test_track_occ_decoder.py)."""

import pytest
import torch

from lags.models.decoders import LaGSDeformableAttention3D, LaGSDualStreamTrackingHead, TrackOccDecoderLayer

from .conftest import BOX_RANGE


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


def _layer_args(chans: int = 16) -> dict:
    torch.manual_seed(0)
    return dict(
        query=torch.randn(1, 3, chans),
        query_pos=torch.randn(1, 3, chans),
        reference_points=torch.rand(1, 3, 3),
        other=torch.randn(1, 2, chans),
        other_pos=torch.randn(1, 2, chans),
        img_tokens=torch.randn(1, 7, chans),
        img_pos=torch.randn(1, 7, chans),
        volume=torch.randn(1, chans, 4, 4, 2),
        gauss_feats=torch.randn(1, 5, chans),
        gauss_pos=torch.randn(1, 5, chans),
    )


def _layer(**kw) -> TrackOccDecoderLayer:
    torch.manual_seed(0)
    cfg = dict(embed_dims=16, num_heads=2, ffn_dims=32, deform_heads=2, deform_points=2, dropout=0.0)
    return TrackOccDecoderLayer(**{**cfg, **kw}).eval()


def test_decoder_layer_reads_every_source_in_the_released_order():
    layer, args = _layer(), _layer_args()
    trace: dict = {}
    out = layer(**args, trace=trace)
    assert out.shape == (1, 3, 16)
    assert tuple(trace) == TrackOccDecoderLayer.ORDER
    assert TrackOccDecoderLayer.ORDER == (
        'self_attn',
        'img_attn',
        'voxel_attn',
        'gauss_attn',
        'stream_attn',
        'ffn',
    )
    torch.testing.assert_close(trace['ffn'], out)
    for name in ('other', 'img_tokens', 'volume', 'gauss_feats', 'img_pos', 'gauss_pos', 'query_pos'):
        # a random change (adding the same vector to every key would leave the softmax unchanged)
        changed = layer(**{**args, name: args[name] + torch.randn_like(args[name])})
        assert (changed - out).abs().max() > 1e-4, name
    with pytest.raises(ValueError, match='with_gaussian_attn'):
        layer(**{**args, 'gauss_feats': None})


def test_decoder_layer_block_switches():
    """Without Gaussian attention (COTR) that block is absent and passes through; an empty other
    stream (no instance queries) skips the stream attention."""
    args = _layer_args()
    plain = _layer(with_gaussian_attn=False)
    assert plain.gauss_attn is None
    trace: dict = {}
    plain(**{**args, 'gauss_feats': None, 'gauss_pos': None}, trace=trace)
    assert torch.equal(trace['gauss_attn'], trace['voxel_attn'])
    trace = {}
    _layer()(**{**args, 'other': args['other'][:, :0], 'other_pos': args['other_pos'][:, :0]}, trace=trace)
    assert torch.equal(trace['stream_attn'], trace['gauss_attn'])


def test_decoder_layer_uses_the_released_voxel_attention():
    attn = _layer().voxel_attn
    assert attn.offset_unit == 0.5 and attn.value_proj.bias is not None
    assert _layer(voxel_offset_unit=1.0).voxel_attn.offset_unit == 1.0


def test_mask_logits_is_the_per_voxel_dot_product():
    embed, volume = torch.randn(2, 2, 3, 5), torch.randn(2, 5, 4, 3, 2)
    logits = LaGSDualStreamTrackingHead.mask_logits(embed, volume)
    assert logits.shape == (2, 2, 3, 4, 3, 2)
    torch.testing.assert_close(logits[1, 0, 2, 3, 0, 1], embed[1, 0, 2] @ volume[1, :, 3, 0, 1])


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


def test_released_init_weights():
    head = LaGSDualStreamTrackingHead(BOX_RANGE, num_instance_queries=4, num_semantic_queries=3, num_layers=1)
    head.init_weights()
    assert torch.equal(head.inst_content.weight, torch.zeros(4, 256))
    assert (head.inst_ref.weight >= 0).all() and (head.inst_ref.weight <= 1).all()
    torch.testing.assert_close(head.inst_cls_head[-1].bias, torch.full((10,), -4.59511985013459))
    assert torch.equal(head.sem_layers[0].voxel_attn.sampling_offsets.bias, torch.zeros(64 * 3 // 2))
