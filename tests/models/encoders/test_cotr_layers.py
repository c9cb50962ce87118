"""The dense (COTR) encoder's layers: camera projection of metric points, the camera averaging of
its spatial cross-attention (the latent Gaussian encoder's :class:`LaGSMultiViewDeformableCrossAttention`)
and the voxel layer's shared values (the latent Gaussian encoder's ops are in tests/models/layers)."""

import pytest
import torch
from torch import nn

from lags.models.layers import LaGSCOTRVoxelLayer, LaGSMultiViewDeformableCrossAttention, project_points

from ._helpers import IMG_SHAPE, camera_lidar2img, small_scene

C = 32


def _to_pm1(u01: float, v01: float) -> list[float]:
    """(u / W, v / H) -> grid-sample space [-1, 1]."""
    return [u01 * 2 - 1, v01 * 2 - 1]


def test_camera_projection_hand_case():
    lidar2img = torch.stack([camera_lidar2img(0.0), camera_lidar2img(torch.pi)])[None]
    pts = torch.tensor([[[2.0, 0.0, 0.0], [2.0, -1.0, 0.5], [-4.0, 1.0, 0.0]]])
    ref, vis = project_points(pts, lidar2img, IMG_SHAPE)
    # Front camera: u = 24 + 24 * (-y) / x, v = 16 + 24 * (-z) / x, normalised by (48, 32).
    torch.testing.assert_close(ref[0, 0, 0], torch.tensor([0.0, 0.0]))
    torch.testing.assert_close(ref[0, 0, 1], torch.tensor(_to_pm1((24 + 12) / 48, (16 - 6) / 32)))
    assert vis[0, 0].tolist() == [True, True, False]
    assert vis[0, 1].tolist() == [False, False, True]
    torch.testing.assert_close(ref[0, 1, 2], torch.tensor(_to_pm1((24 + 6) / 48, 0.5)))
    with pytest.raises(ValueError, match='ego2img'):
        project_points(pts, lidar2img[0], IMG_SHAPE)


def test_sca_averages_over_the_cameras_that_see_a_point():
    torch.manual_seed(0)
    sca = LaGSMultiViewDeformableCrossAttention(embed_dims=C, num_heads=4, num_levels=1, num_points=2)
    sca = sca.double().eval()
    sca.norm = nn.Identity()  # expose the residual branch: out - query = output_proj(camera mean)
    _, img_feats, lidar2img = small_scene(channels=C)
    img_feats = [f.detach().double() for f in img_feats]
    pts = torch.tensor([[[2.0, 0.3, 0.1], [-2.0, 0.2, 0.0], [0.0, 3.0, 0.0]]], dtype=torch.float64)
    q = torch.randn(1, 3, C, dtype=torch.float64)
    pos = torch.randn(1, 3, C, dtype=torch.float64)
    ref, vis = project_points(pts, lidar2img.double(), IMG_SHAPE)
    assert vis[0].T.tolist() == [[True, False], [False, True], [False, False]]
    with torch.no_grad():
        out = sca(q, pos, img_feats, ref, vis)
        # a point seen by one camera: that camera alone
        for p, cam in ((0, 0), (1, 1)):
            alone = sca(
                q, pos, [img_feats[0][:, cam : cam + 1]], ref[:, cam : cam + 1], vis[:, cam : cam + 1]
            )
            torch.testing.assert_close(out[:, p], alone[:, p])
        # seen by both cameras: the mean of the two (output_proj is affine)
        both = sca(q, pos, img_feats, ref, torch.ones_like(vis))
        per_cam = [
            sca(q, pos, [img_feats[0][:, i : i + 1]], ref[:, i : i + 1], torch.ones_like(vis[:, :1]))
            for i in range(2)
        ]
        torch.testing.assert_close(both - q, (per_cam[0] + per_cam[1] - 2 * q) / 2)
    # seen by no camera: the output bias only
    torch.testing.assert_close(out[0, 2] - q[0, 2], sca.output_proj.bias.detach())


def test_cotr_voxel_layer_shares_embed_dims_and_levels_with_its_cross_attention():
    sca_cfg = dict(num_points=2)
    layer = LaGSCOTRVoxelLayer(embed_dims=C, num_heads=4, num_levels=2, dropout=0.2, sca_cfg=sca_cfg)
    assert isinstance(layer.cross_attn, LaGSMultiViewDeformableCrossAttention)
    assert layer.cross_attn.num_levels == 2 and layer.cross_attn.embed_dims == C
    assert layer.cross_attn.num_points == 2 and layer.cross_attn.drop.p == 0.2
    assert layer.ffn.drop.p == 0.2 and layer.self_attn.dropout.p == 0.2
    with pytest.raises(ValueError, match='embed_dims'):
        LaGSCOTRVoxelLayer(embed_dims=C, num_heads=4, sca_cfg=dict(embed_dims=16))
    with pytest.raises(ValueError, match='num_levels'):
        LaGSCOTRVoxelLayer(embed_dims=C, num_heads=4, num_levels=1, sca_cfg=dict(num_levels=3))
    # dropout is only a default: sca_cfg may give its own.
    own = LaGSCOTRVoxelLayer(embed_dims=C, num_heads=4, dropout=0.2, sca_cfg=dict(dropout=0.3))
    assert own.cross_attn.drop.p == 0.3
