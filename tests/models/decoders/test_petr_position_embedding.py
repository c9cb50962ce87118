"""LaGSPETRPositionEmbedding3D geometry (the decoders' camera-ray encoding) and sine_encoding."""

from __future__ import annotations

import math

import pytest
import torch
from mmdet3d.registry import MODELS

from lags.models.layers import sine_encoding

from .conftest import make_lidar2img


def _pe(**kw):
    cfg = dict(
        type='LaGSPETRPositionEmbedding3D', embed_dims=16, depth_num=4, depth_start=1.0, depth_max=45.0
    )
    cfg.update(kw)
    return MODELS.build(cfg)


def test_depth_bins_hand_values():
    # i (i + 1) / 20 for i = 0..3 is 0, 0.1, 0.3, 0.6 of the 44 m range.
    torch.testing.assert_close(_pe().bin_depths(), torch.tensor([1.0, 5.4, 14.2, 27.4]))


def test_lifted_points_project_back_to_pixel_centres():
    pe = _pe()
    l2i = make_lidar2img(1, 3)
    pts = pe.points(torch.linalg.inv(l2i), (4, 6), (32, 48))  # [1, 3, 4, 6, D, 3]
    assert pts.shape == (1, 3, 4, 6, 4, 3)
    hom = torch.cat([pts, torch.ones_like(pts[..., :1])], -1)
    img = torch.einsum('bnij,bnhwdj->bnhwdi', l2i, hom)
    depth = img[..., 2]
    torch.testing.assert_close(depth, pe.bin_depths().expand_as(depth), atol=1e-4, rtol=1e-5)
    u, v = img[..., 0] / depth, img[..., 1] / depth
    # cell (h, w) of a 4x6 map over a 32x48 image has its centre at ((w + 0.5) * 8, (h + 0.5) * 8)
    torch.testing.assert_close(u[0, 1, 2, 5, 3], torch.tensor(44.0), atol=1e-3, rtol=0)
    torch.testing.assert_close(v[0, 1, 2, 5, 3], torch.tensor(20.0), atol=1e-3, rtol=0)


def test_embedding_depends_only_on_the_3d_frustum():
    torch.manual_seed(0)
    pe = _pe()
    l2i = make_lidar2img(2, 2)
    emb = pe((4, 6), l2i, (32, 48))
    assert emb.shape == (2, 2, 16, 4, 6)
    # A camera with twice the resolution (intrinsics x2) sees the same rays through the same 4x6 cells.
    scale = torch.diag(torch.tensor([2.0, 2.0, 1.0, 1.0]))
    emb_hi = pe((4, 6), scale @ l2i, (64, 96))
    torch.testing.assert_close(emb_hi, emb, atol=1e-5, rtol=1e-5)
    # Cameras looking elsewhere see other points.
    assert (emb[:, 0] - emb[:, 1]).abs().max() > 1e-3
    # Swapping the cameras swaps the embeddings.
    torch.testing.assert_close(pe((4, 6), l2i.flip(1), (32, 48)), emb.flip(1))


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match='lidar2img'):
        _pe()((4, 6), torch.eye(4)[None], (32, 48))
    with pytest.raises(ValueError, match='position_range'):
        _pe(position_range=(0, 0, 0, 1, 1))


def test_sine_encoding_hand_values():
    enc = sine_encoding(torch.tensor([[0.25, 0.0]]), num_feats=4, temperature=100.0)
    a0, a1 = math.pi / 2, math.pi / 20  # 2 pi 0.25 / 1 and 2 pi 0.25 / 100**0.5
    expected = torch.tensor([[math.sin(a0), math.cos(a0), math.sin(a1), math.cos(a1), 0.0, 1.0, 0.0, 1.0]])
    torch.testing.assert_close(enc, expected)
    with pytest.raises(ValueError, match='even'):
        sine_encoding(torch.zeros(1, 3), num_feats=3)
