"""Unit tests of the released encoder transformer's ops (the parity test covers their numerics)."""

from __future__ import annotations

import pytest
import torch
from mmdet3d.registry import MODELS

from lags.models.layers import (
    FINE_ONLY_OPS,
    LAYER_OPS,
    LaGSHierarchicalGaussianLayer,
    LaGSHierarchicalGaussianTransformer,
    LaGSMultiViewDeformableCrossAttention,
    LaGSPostNormAttention,
    LaGSPostNormFFN,
    LaGSSlidingWindowSelfAttention,
    SMSALayer,
    project_keypoints,
)
from lags.models.layers.post_norm_residual import PostNormResidual


def test_unseen_queries_get_the_output_bias_only():
    torch.manual_seed(0)
    sca = LaGSMultiViewDeformableCrossAttention(embed_dims=8, num_heads=2, num_levels=1, num_points=2).eval()
    query = torch.randn(1, 3, 8)
    feats = [torch.randn(1, 2, 8, 4, 5)]
    ref = torch.zeros(1, 2, 3, 2)
    valid = torch.tensor([[[True, False, False], [True, True, False]]])
    out = sca(query, None, feats, ref, valid)
    assert torch.allclose(out[0, 2], sca.norm(query[0, 2] + sca.output_proj.bias))
    with pytest.raises(ValueError, match='image levels'):
        sca(query, None, feats * 2, ref, valid)
    with pytest.raises(ValueError, match='ref_points'):
        sca(query, None, feats, ref[:, :1], valid)


def test_projection_marks_points_behind_the_camera_invalid():
    ego2img = torch.eye(4).expand(1, 1, 4, 4).clone()
    ego2img[..., 0, 2] = 5.0  # u = x + 5 z, v = y + 5 z, depth z
    ego2img[..., 1, 2] = 5.0
    coords = torch.tensor([[[0.5, 0.5, 1.0], [0.5, 0.5, 0.0]]])  # z = +1 m / -1 m in the box below
    ref, valid = project_keypoints(coords, ego2img, (10, 10), (-1, -1, -1, 1, 1, 1))
    assert valid.tolist() == [[[True, False]]]
    assert torch.allclose(ref[0, 0, 0], torch.zeros(2))  # (5, 5) px in a 10 x 10 image


def test_smsa_is_equivariant_to_the_input_order_within_a_stream():
    torch.manual_seed(0)
    smsa = SMSALayer(embed_dims=8, num_heads=2, window=4, coord_range=(0, 0, 0, 1, 1, 1)).eval()
    q = [torch.randn(1, 3, 8), torch.randn(1, 7, 8)]
    c = [torch.rand(1, 3, 3), torch.rand(1, 7, 3)]
    out = smsa(q, [None, None], c)
    perm = torch.randperm(7)
    out_p = smsa([q[0], q[1][:, perm]], [None, None], [c[0], c[1][:, perm]])
    assert torch.allclose(out[1][:, perm], out_p[1], atol=1e-6)
    assert torch.allclose(out[0], out_p[0], atol=1e-6)
    # cross-stream exchange: changing the coarse tokens changes the fine output
    out_c = smsa([torch.randn(1, 3, 8), q[1]], [None, None], c)
    assert not torch.allclose(out_c[1], out[1])
    with pytest.raises(ValueError, match='streams'):
        smsa(q[:1], [None], c[:1])


def test_smsa_is_the_registered_design_name():
    smsa = MODELS.build(dict(type='SMSALayer', embed_dims=8, num_heads=2))
    assert isinstance(smsa, SMSALayer) and smsa.stream_names == ('coarse', 'fine')
    for retired in ('LaGSMultiStreamSMSA', 'LaGSFineStreamLayer', 'LaGSCoarseStreamLayer'):
        assert MODELS.get(retired) is None, retired


SMALL = dict(
    embed_dims=16,
    num_layers=2,
    num_heads=2,
    img_channels=(4,),
    ffn_hidden=8,
    fine_window=4,
    num_points=2,
    query_pos=dict(num_feats=4),
    ray_pos=dict(depth_bins=2, hidden_dims=8),
    image_pos=dict(num_feats=4, hidden_dims=8),
)


def _scene(seed=0):
    gen = torch.Generator().manual_seed(seed)
    queries = {'coarse': torch.randn(1, 3, 16, generator=gen), 'fine': torch.randn(1, 9, 16, generator=gen)}
    coords = {'coarse': torch.rand(1, 3, 3, generator=gen), 'fine': torch.rand(1, 9, 3, generator=gen)}
    ego2img = torch.eye(4).expand(1, 2, 4, 4).clone()
    ego2img[..., 0, 2] = ego2img[..., 1, 2] = 5.0  # u = x + 5 z, v = y + 5 z, depth z: all points seen
    img = [torch.randn(1, 2, 4, 3, 5, generator=gen)]
    return img, queries, coords, ego2img


def test_transformer_shapes_and_errors():
    model = LaGSHierarchicalGaussianTransformer(**SMALL).eval()
    queries = {'coarse': torch.randn(1, 3, 16), 'fine': torch.randn(1, 9, 16)}
    coords = {'coarse': torch.rand(1, 3, 3), 'fine': torch.rand(1, 9, 3)}
    ego2img = torch.eye(4).expand(1, 2, 4, 4)
    out = model([torch.randn(1, 2, 4, 3, 5)], queries, coords, ego2img, ego2img, (12, 20))
    assert out['coarse'].shape == (1, 2, 3, 16) and out['fine'].shape == (1, 2, 9, 16)
    with pytest.raises(ValueError, match='image levels'):
        model([torch.randn(1, 2, 4, 3, 5)] * 2, queries, coords, ego2img, ego2img, (12, 20))
    with pytest.raises(ValueError, match='lacks streams'):
        model([torch.randn(1, 2, 4, 3, 5)], queries, {'coarse': coords['coarse']}, ego2img, ego2img, (12, 20))
    with pytest.raises(ValueError, match='cross_attn_level'):
        LaGSHierarchicalGaussianTransformer(img_channels=(256,), cross_attn_level=2)
    with pytest.raises(ValueError, match=r'\(coarse, fine\) or \(fine,\)'):
        LaGSHierarchicalGaussianTransformer(stream_names=('a', 'b', 'c'))


def test_one_stream_transformer_has_only_the_fine_ops():
    two = LaGSHierarchicalGaussianTransformer(**SMALL)
    one = LaGSHierarchicalGaussianTransformer(**SMALL, stream_names=('fine',))
    assert one.layers[0].ops == FINE_ONLY_OPS and two.layers[0].ops == LAYER_OPS
    keys_two, keys_one = set(two.state_dict()), set(one.state_dict())
    assert keys_one < keys_two  # the one-stream keys are the two-stream transformer's fine keys
    dropped = {
        k.split('.')[0] if not k.startswith('layers.') else k.split('.')[2] for k in keys_two - keys_one
    }
    assert dropped == {
        'ray_pos_embed',
        'image_pos_embed',
        'query_pos_embeds',
        'coarse_self_attn',
        'coarse_img_attn',
        'coarse_ffn',
        'cross_stream_attn',
        'coarse_post_ffn',
    }
    assert not any('.coarse' in k for k in keys_one if k.startswith('query_pos_embeds'))
    img, queries, coords, ego2img = _scene()
    out = one.eval()(img, {'fine': queries['fine']}, {'fine': coords['fine']}, ego2img, ego2img, (12, 20))
    assert set(out) == {'fine'} and out['fine'].shape == (1, 2, 9, 16)
    with pytest.raises(ValueError, match='coarse queries must be None'):
        one.layers[0](queries['coarse'], queries['fine'], {})
    with pytest.raises(ValueError, match='coarse queries must be given'):
        two.layers[0](None, queries['fine'], {})


@pytest.mark.parametrize('dtype', [torch.float64, torch.float32])
def test_one_stream_layer_is_the_two_stream_layer_without_its_coarse_ops(dtype):
    """Invariant: with the two-stream layer's weights, the one-stream layer computes the two-stream
    layer's fine ops in order (self-attention, image attention, FFN, post-FFN), the SMSA skipped."""
    torch.manual_seed(0)
    two = LaGSHierarchicalGaussianTransformer(**SMALL).to(dtype).eval()
    one = LaGSHierarchicalGaussianTransformer(**SMALL, stream_names=('fine',)).to(dtype).eval()
    missing, unexpected = one.load_state_dict(two.state_dict(), strict=False)
    assert not missing and unexpected  # every one-stream weight comes from the two-stream model
    img, queries, coords, ego2img = _scene()
    img = [f.to(dtype) for f in img]
    queries = {k: v.to(dtype) for k, v in queries.items()}
    coords = {k: v.to(dtype) for k, v in coords.items()}
    ego2img = ego2img.to(dtype)
    with torch.no_grad():
        ctx = two.prepare(img, coords, ego2img, ego2img, (12, 20))
        expected, fine = [], queries['fine']
        pos = ctx['query_pos']['fine']
        for layer in two.layers:
            fine = layer.fine_self_attn(fine, pos)
            fine = layer.fine_img_attn(
                fine, pos, ctx['img_feats'], ctx['ref_points']['fine'], ctx['ref_valid']['fine']
            )
            fine = layer.fine_post_ffn(layer.fine_ffn(fine))
            expected.append(fine)
        out = one(img, {'fine': queries['fine']}, {'fine': coords['fine']}, ego2img, ego2img, (12, 20))
        trace = {}
        one.layers[0](
            None,
            queries['fine'],
            one.prepare(img, {'fine': coords['fine']}, ego2img, ego2img, (12, 20)),
            trace,
        )
    torch.testing.assert_close(out['fine'], torch.stack(expected, 1), rtol=0, atol=0)
    assert tuple(trace) == FINE_ONLY_OPS
    # and the full two-stream layer differs (the SMSA mixes the coarse stream in)
    with torch.no_grad():
        full = two(img, queries, coords, ego2img, ego2img, (12, 20))['fine']
    assert not torch.allclose(full, out['fine'])


def test_layer_state_dict_keys_follow_the_released_op_order():
    layer = LaGSHierarchicalGaussianLayer(
        embed_dims=16, num_heads=2, ffn_hidden=8, fine_window=4, num_points=2
    )
    order = list(dict.fromkeys(k.split('.')[0] for k in layer.state_dict()))
    assert tuple(order) == LAYER_OPS
    fine = LaGSHierarchicalGaussianLayer(embed_dims=16, num_heads=2, stream_names=('fine',))
    assert tuple(dict.fromkeys(k.split('.')[0] for k in fine.state_dict())) == FINE_ONLY_OPS


@pytest.mark.parametrize(
    'op',
    [
        LaGSMultiViewDeformableCrossAttention,
        LaGSPostNormAttention,
        LaGSSlidingWindowSelfAttention,
        SMSALayer,
    ],
)
def test_every_multi_head_op_names_itself_when_the_heads_do_not_divide_the_width(op):
    with pytest.raises(ValueError, match=rf'{op.__name__}: embed_dims 10 % num_heads 4 != 0'):
        op(embed_dims=10, num_heads=4)


def test_post_norm_ops_share_one_residual():
    """norm(x + dropout(branch)) in every op: the FFN's output is its residual of its own branch."""
    torch.manual_seed(0)
    ffn = LaGSPostNormFFN(embed_dims=8, hidden_dims=4).eval()
    assert isinstance(ffn, PostNormResidual)
    x = torch.randn(2, 3, 8)
    branch = ffn.fc_out(ffn.act(ffn.fc_in(x)))
    torch.testing.assert_close(
        ffn(x), torch.nn.functional.layer_norm(x + branch, (8,), ffn.norm.weight, ffn.norm.bias)
    )
