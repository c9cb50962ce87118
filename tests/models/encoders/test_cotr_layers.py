"""The dense (COTR) encoder's layers: camera projection, spatial cross-attention (SCA) and the voxel
layer's shared values (the latent Gaussian encoder's ops are in tests/models/layers)."""

import pytest
import torch

from lags.models.layers import LaGSCOTRVoxelLayer, LaGSSpatialCrossAttention, project_to_cameras

from ._helpers import IMG_SHAPE, camera_lidar2img, small_scene

C = 32


def test_camera_projection_hand_case():
    lidar2img = torch.stack([camera_lidar2img(0.0), camera_lidar2img(torch.pi)])[None]
    pts = torch.tensor([[[2.0, 0.0, 0.0], [2.0, -1.0, 0.5], [-4.0, 1.0, 0.0]]])
    uv, vis = project_to_cameras(pts, lidar2img, IMG_SHAPE)
    # Front camera: u = 24 + 24 * (-y) / x, v = 16 + 24 * (-z) / x, normalised by (48, 32).
    torch.testing.assert_close(uv[0, 0, 0], torch.tensor([0.5, 0.5]))
    torch.testing.assert_close(uv[0, 0, 1], torch.tensor([(24 + 12) / 48, (16 - 6) / 32]))
    assert vis[0, 0].tolist() == [True, True, False]
    assert vis[0, 1].tolist() == [False, False, True]
    torch.testing.assert_close(uv[0, 1, 2], torch.tensor([(24 + 6) / 48, 0.5]))


def test_sca_averages_over_the_cameras_that_see_a_point():
    torch.manual_seed(0)
    sca = LaGSSpatialCrossAttention(embed_dims=C, num_heads=4, num_levels=1, num_points=2).double()
    _, img_feats, lidar2img = small_scene(channels=C)
    img_feats = [f.detach().double() for f in img_feats]
    pts = torch.tensor([[[2.0, 0.3, 0.1], [-2.0, 0.2, 0.0], [0.0, 3.0, 0.0]]], dtype=torch.float64)
    q = torch.randn(1, 3, C, dtype=torch.float64)
    pos = torch.randn(1, 3, C, dtype=torch.float64)
    out = sca(q, pos, pts, img_feats, lidar2img, IMG_SHAPE)
    uv, vis = project_to_cameras(pts, lidar2img, IMG_SHAPE)
    assert vis[0].T.tolist() == [[True, False], [False, True], [False, False]]
    for p, cam in ((0, 0), (1, 1)):
        feat = img_feats[0][:, cam].flatten(2).transpose(1, 2)
        direct = sca.attn(
            query=q[:, p : p + 1],
            value=feat,
            identity=torch.zeros(()),
            query_pos=pos[:, p : p + 1],
            reference_points=uv[:, cam, p : p + 1, None].double(),
            spatial_shapes=torch.tensor([[4, 6]]),
            level_start_index=torch.tensor([0]),
        )
        torch.testing.assert_close(out[:, p], direct[:, 0])
    assert out[0, 2].abs().max() == 0, 'a point seen by no camera must get no update'


def test_cotr_voxel_layer_shares_embed_dims_and_levels_with_its_cross_attention():
    sca_cfg = dict(num_points=2)
    layer = LaGSCOTRVoxelLayer(embed_dims=C, num_heads=4, num_levels=2, dropout=0.2, sca_cfg=sca_cfg)
    assert layer.cross_attn.num_levels == 2 and layer.cross_attn.attn.embed_dims == C
    assert layer.cross_attn.attn.num_points == 2 and layer.cross_attn.attn.dropout.p == 0.2
    with pytest.raises(ValueError, match='embed_dims'):
        LaGSCOTRVoxelLayer(embed_dims=C, num_heads=4, sca_cfg=dict(embed_dims=16))
    with pytest.raises(ValueError, match='num_levels'):
        LaGSCOTRVoxelLayer(embed_dims=C, num_heads=4, num_levels=1, sca_cfg=dict(num_levels=3))
    # dropout is only a default: sca_cfg may give its own.
    own = LaGSCOTRVoxelLayer(embed_dims=C, num_heads=4, dropout=0.2, sca_cfg=dict(dropout=0.3))
    assert own.cross_attn.attn.dropout.p == 0.3
