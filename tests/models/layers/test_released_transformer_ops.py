"""Unit tests of the released encoder transformer's ops (the parity test covers their numerics)."""

from __future__ import annotations

import pytest
import torch

from lags.models.layers import (
    LaGSHierarchicalGaussianTransformer,
    LaGSMultiStreamSMSA,
    LaGSMultiViewDeformableCrossAttention,
    project_keypoints,
)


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
    smsa = LaGSMultiStreamSMSA(embed_dims=8, num_heads=2, window=4, coord_range=(0, 0, 0, 1, 1, 1)).eval()
    q = [torch.randn(1, 3, 8), torch.randn(1, 7, 8)]
    c = [torch.rand(1, 3, 3), torch.rand(1, 7, 3)]
    out = smsa(q, [None, None], c)
    perm = torch.randperm(7)
    out_p = smsa([q[0], q[1][:, perm]], [None, None], [c[0], c[1][:, perm]])
    assert torch.allclose(out[1][:, perm], out_p[1], atol=1e-6)
    assert torch.allclose(out[0], out_p[0], atol=1e-6)
    with pytest.raises(ValueError, match='streams'):
        smsa(q[:1], [None], c[:1])


def test_transformer_shapes_and_errors():
    model = LaGSHierarchicalGaussianTransformer(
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
    ).eval()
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
