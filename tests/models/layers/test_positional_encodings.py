"""lags.models.layers.positional_encodings: features against hand formulas (float64), the registered
pairs that are one computation, and their state-dict key layouts."""

from __future__ import annotations

import math

import pytest
import torch

from lags.models.layers import (
    LaGSKeypointSineEncoding,
    LaGSMultiViewSineEmbedding,
    LaGSMultiViewSineEncoding,
    LaGSPerspectiveRayEncoding,
    LaGSPETRPositionEmbedding3D,
    image_padding_mask,
    multiview_sine_features,
    ray_depths,
    ray_points,
)


def test_keypoint_features_layout_is_y_x_z():
    coords = torch.tensor([[0.1, 0.2, 0.3]])
    enc = LaGSKeypointSineEncoding(embed_dims=8, num_feats=4)
    emb = enc.features(coords)
    y = 0.2 * 2 * math.pi
    assert emb.shape == (1, 12)
    assert torch.allclose(emb[0, :2], torch.tensor([math.sin(y), math.cos(y)]))
    assert enc(coords).shape == (1, 8)
    with pytest.raises(ValueError, match=r'\(\.\.\., 3\)'):
        enc(torch.zeros(2, 2))
    with pytest.raises(ValueError, match='axis_order'):
        LaGSKeypointSineEncoding(axis_order=(0, 0, 2))


def test_padding_mask_and_sine_blocks():
    mask = image_padding_mask((4, 5), (8, 10), (0, 2, 0, 2))
    assert mask.shape == (4, 5) and mask[-1].all() and not mask[0, 0]
    enc = LaGSMultiViewSineEncoding(embed_dims=8, num_feats=4, hidden_dims=8)
    feats = enc.sine_features(mask.expand(1, 2, 4, 5))
    assert feats.shape == (1, 2, 12, 4, 5)
    assert enc(mask.expand(1, 2, 4, 5)).shape == (1, 2, 8, 4, 5)
    with pytest.raises(ValueError, match=r'LaGSMultiViewSineEncoding: padding_mask must be \(B, N, h, w\)'):
        enc(mask)
    with pytest.raises(ValueError, match='even'):
        LaGSMultiViewSineEmbedding(num_feats=3)


def test_multiview_sine_features_match_the_hand_formula_float64():
    torch.manual_seed(0)
    num_feats, temp, eps, scale = 4, 50.0, 1e-6, 2 * math.pi
    mask = torch.rand(2, 3, 4, 5) > 0.6
    feats = multiview_sine_features(mask, num_feats, temp, eps=eps, dtype=torch.float64)
    assert feats.shape == (2, 3, 3 * num_feats, 4, 5)
    valid = (~mask).double()
    half = num_feats // 2
    for axis in range(3):  # camera, row, column
        count = valid.cumsum(axis + 1)
        x = count / (count.narrow(axis + 1, count.shape[axis + 1] - 1, 1) + eps) * scale
        for k in range(half):
            wave = temp ** (2 * k / num_feats)
            block = feats[:, :, axis * num_feats : (axis + 1) * num_feats]
            torch.testing.assert_close(block[:, :, k], (x / wave).sin(), rtol=0, atol=1e-12)
            torch.testing.assert_close(block[:, :, half + k], (x / wave).cos(), rtol=0, atol=1e-12)


def test_ray_points_match_the_hand_formula_float64():
    torch.manual_seed(0)
    img2ego = torch.randn(1, 2, 4, 4, dtype=torch.float64)
    depths = ray_depths(3, (1.0, 7.0), 'quadratic', torch.float64)
    torch.testing.assert_close(depths, torch.tensor([1.0, 2.0, 4.0], dtype=torch.float64))
    pts = ray_points(img2ego, (2, 3), (8, 12), depths, pixel_offset=0.5)
    assert pts.shape == (1, 2, 2, 3, 3, 3)
    for n, i, j, k in ((0, 0, 0, 0), (1, 1, 2, 2), (1, 0, 1, 1)):
        d = depths[k].item()
        pix = torch.tensor([(j + 0.5) * 4 * d, (i + 0.5) * 4 * d, d, 1.0], dtype=torch.float64)
        torch.testing.assert_close(pts[0, n, i, j, k], (img2ego[0, n] @ pix)[:3], rtol=0, atol=1e-12)


def test_ray_encoding_bins_and_shape_errors():
    enc = LaGSPerspectiveRayEncoding(embed_dims=8, depth_bins=4, depth_range=(1.0, 9.0), hidden_dims=8)
    assert torch.allclose(enc.bin_depths(), torch.tensor([1.0, 1.8, 3.4, 5.8]))
    lin = LaGSPerspectiveRayEncoding(depth_bins=4, depth_range=(1.0, 9.0), scaling='linear')
    assert torch.allclose(lin.bin_depths(), torch.tensor([1.0, 3.0, 5.0, 7.0]))
    out = enc(torch.eye(4).expand(1, 2, 4, 4), (3, 5), (6, 10))
    assert out.shape == (1, 2, 8, 3, 5)
    with pytest.raises(ValueError, match=r'img2ego must be \(B, N, 4, 4\)'):
        enc(torch.eye(4), (3, 5), (6, 10))
    with pytest.raises(ValueError, match='scaling'):
        LaGSPerspectiveRayEncoding(scaling='sid')
    with pytest.raises(ValueError, match='depth_range'):
        LaGSPerspectiveRayEncoding(depth_range=(1.0,))


def test_state_dict_keys_follow_the_place_of_use():
    # Encoder transformer: mlp.{0,2}; tracking head / decoders: encoder.{0,2} (converted-checkpoint keys).
    keys = ['0.weight', '0.bias', '2.weight', '2.bias']
    assert list(LaGSMultiViewSineEncoding(8, 4, 16).state_dict()) == [f'mlp.{k}' for k in keys]
    assert list(LaGSPerspectiveRayEncoding(8, 4, hidden_dims=16).state_dict()) == [f'mlp.{k}' for k in keys]
    emb = LaGSMultiViewSineEmbedding(8, 4).state_dict()
    assert list(emb) == [f'encoder.{k}' for k in keys] and emb['encoder.0.weight'].shape == (32, 12, 1, 1)
    petr = LaGSPETRPositionEmbedding3D(8, depth_num=4).state_dict()
    assert list(petr) == [f'encoder.{k}' for k in keys] and petr['encoder.0.weight'].shape == (32, 12, 1, 1)


def test_registered_pairs_are_one_computation_float64():
    torch.manual_seed(0)
    mask = torch.rand(2, 3, 4, 5) > 0.7
    emb = LaGSMultiViewSineEmbedding(8, 6).double()
    enc = LaGSMultiViewSineEncoding(8, 6, hidden_dims=32).double()
    enc.mlp.load_state_dict(emb.encoder.state_dict())
    assert torch.equal(emb(mask), enc(mask))

    prange = (-61.2, -61.2, -10.0, 61.2, 61.2, 10.0)
    petr = LaGSPETRPositionEmbedding3D(
        8, depth_num=5, depth_max=61.2, position_range=prange, pixel_offset=0.0, clamp_normalised=False
    ).double()
    ray = LaGSPerspectiveRayEncoding(
        8, depth_bins=5, depth_range=(1.0, 61.2), position_range=prange, hidden_dims=32
    ).double()
    ray.mlp.load_state_dict(petr.encoder.state_dict())
    lidar2img = torch.eye(4, dtype=torch.float64).repeat(1, 2, 1, 1)
    lidar2img[..., :3, :3] += 0.2 * torch.randn(1, 2, 3, 3, dtype=torch.float64)
    lidar2img[..., :2, :3] *= 50.0
    img2lidar = torch.linalg.inv(lidar2img)
    out = petr((4, 6), lidar2img, (64, 96), img2lidar=img2lidar)
    assert out.shape == (1, 2, 8, 4, 6)
    assert torch.equal(out, ray(img2lidar, (4, 6), (64, 96)))
