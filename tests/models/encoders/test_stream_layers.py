"""WSA, SCA, the two stream layers and SMSA: reference checks and permutation equivariance."""

import pytest
import torch

from lags.models.layers import (
    LaGSCoarseStreamLayer,
    LaGSCOTRVoxelLayer,
    LaGSFineStreamLayer,
    LaGSSerializedWindowAttention,
    LaGSSpatialCrossAttention,
    SMSALayer,
    project_to_cameras,
    serialization_order,
)
from lags.structures import GridSpec

from ._helpers import IMG_SHAPE, SMALL_RANGE, SMALL_VOXEL, camera_lidar2img, small_scene

SMALL_GRID_SPEC = GridSpec(SMALL_RANGE, SMALL_VOXEL)

C = 32


def random_points(num, seed, batch=1):
    gen = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(SMALL_RANGE[:3]), torch.tensor(SMALL_RANGE[3:])
    coords = lo + (hi - lo) * torch.rand(batch, num, 3, generator=gen)
    feats = torch.randn(batch, num, C, generator=gen)
    pos = torch.randn(batch, num, C, generator=gen)
    return feats, pos, coords


def permuted(perm, *tensors):
    return [t[:, perm] for t in tensors]


def test_wsa_matches_dense_band_attention_in_curve_order():
    torch.manual_seed(0)
    attn = LaGSSerializedWindowAttention(grid=SMALL_GRID_SPEC, embed_dims=C, num_heads=4, window=6).double()
    assert attn.grid is SMALL_GRID_SPEC
    x, pos, coords = (t.double() for t in random_points(40, 1))
    out = attn(x, pos, coords)
    perm, _ = serialization_order(coords, SMALL_RANGE)
    xs, ps = x[0, perm[0]], pos[0, perm[0]]
    q = attn.q_proj(xs + ps).view(40, 4, 8).transpose(0, 1)
    k = attn.k_proj(xs + ps).view(40, 4, 8).transpose(0, 1)
    v = attn.v_proj(xs).view(40, 4, 8).transpose(0, 1)
    i = torch.arange(40)
    band = (i[:, None] - i[None, :]).abs() <= 3
    w = (q @ k.transpose(1, 2) / 8**0.5).masked_fill(~band, float('-inf')).softmax(-1)
    ref = attn.out_proj((w @ v).transpose(0, 1).reshape(40, C))
    expected = torch.empty_like(ref)
    expected[perm[0]] = ref
    torch.testing.assert_close(out[0], expected)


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


def layer_inputs(num, seed):
    x, pos, coords = random_points(num, seed)
    _, img_feats, lidar2img = small_scene(channels=C, seed=seed)
    return x, pos, coords, [f.detach() for f in img_feats], lidar2img


@pytest.mark.parametrize('layer_cls', [LaGSFineStreamLayer, LaGSCoarseStreamLayer])
def test_stream_layers_are_equivariant_to_point_permutations(layer_cls):
    torch.manual_seed(0)
    kwargs = dict(embed_dims=C, num_heads=4, ffn_channels=48)
    if layer_cls is LaGSFineStreamLayer:
        kwargs.update(window=8, grid=SMALL_GRID_SPEC, sca_cfg=dict(num_heads=4, num_points=2))
    else:
        kwargs.update(num_cams=2)
    layer = layer_cls(**kwargs).double().eval()
    x, pos, coords, img_feats, lidar2img = layer_inputs(60, 2)
    x, pos, coords = x.double(), pos.double(), coords.double()
    img_feats = [f.double() for f in img_feats]
    out = layer(x, pos, coords, img_feats, lidar2img, IMG_SHAPE)
    perm = torch.randperm(60, generator=torch.Generator().manual_seed(5))
    out_p = layer(*permuted(perm, x, pos, coords), img_feats, lidar2img, IMG_SHAPE)
    torch.testing.assert_close(out_p, out[:, perm])
    assert out.shape == x.shape
    assert not torch.allclose(out, x), 'the layer changed nothing'


def test_smsa_is_equivariant_and_mixes_streams():
    torch.manual_seed(0)
    smsa = (
        SMSALayer(grid=SMALL_GRID_SPEC.to_dict(), num_streams=2, embed_dims=C, num_heads=4, window=8)
        .double()
        .eval()
    )
    fine = [t.double() for t in random_points(50, 3)]
    coarse = [t.double() for t in random_points(12, 4)]
    out = smsa([fine[0], coarse[0]], [fine[1], coarse[1]], [fine[2], coarse[2]])
    assert [o.shape for o in out] == [fine[0].shape, coarse[0].shape]
    pf = torch.randperm(50, generator=torch.Generator().manual_seed(6))
    pc = torch.randperm(12, generator=torch.Generator().manual_seed(7))
    fp, cp = permuted(pf, *fine), permuted(pc, *coarse)
    out_p = smsa([fp[0], cp[0]], [fp[1], cp[1]], [fp[2], cp[2]])
    torch.testing.assert_close(out_p[0], out[0][:, pf])
    torch.testing.assert_close(out_p[1], out[1][:, pc])
    # Cross-stream exchange: changing the coarse features changes the fine output.
    out_c = smsa([fine[0], torch.randn_like(coarse[0])], [fine[1], coarse[1]], [fine[2], coarse[2]])
    assert not torch.allclose(out_c[0], out[0])
    with pytest.raises(ValueError, match='streams'):
        smsa([fine[0]], [fine[1]], [fine[2]])


def test_layers_hand_the_grid_to_their_window_attention():
    smsa = SMSALayer(grid=SMALL_GRID_SPEC.to_dict(), num_streams=2, embed_dims=C, num_heads=4, window=8)
    fine = LaGSFineStreamLayer(grid=SMALL_GRID_SPEC, embed_dims=C, num_heads=4, window=8, ffn_channels=48)
    assert smsa.grid == SMALL_GRID_SPEC and smsa.attn.grid == SMALL_GRID_SPEC
    assert fine.grid is SMALL_GRID_SPEC and fine.self_attn.grid is SMALL_GRID_SPEC
    for cls in (LaGSSerializedWindowAttention, SMSALayer, LaGSFineStreamLayer):
        with pytest.raises(TypeError, match='grid'):
            cls(embed_dims=C, num_heads=4)


def test_fine_layer_shares_embed_dims_and_levels_with_its_cross_attention():
    fine = LaGSFineStreamLayer(
        grid=SMALL_GRID_SPEC, embed_dims=C, num_heads=4, num_levels=2, dropout=0.1, sca_cfg=dict(num_heads=2)
    )
    sca = fine.cross_attn
    assert isinstance(sca, LaGSSpatialCrossAttention) and sca.num_levels == 2
    assert sca.attn.embed_dims == C and sca.attn.num_heads == 2 and sca.attn.dropout.p == 0.1
    # dropout is only a default: sca_cfg may give its own.
    own = LaGSFineStreamLayer(grid=SMALL_GRID_SPEC, embed_dims=C, num_heads=4, sca_cfg=dict(dropout=0.3))
    assert own.cross_attn.attn.dropout.p == 0.3
    with pytest.raises(ValueError, match='embed_dims'):
        LaGSFineStreamLayer(grid=SMALL_GRID_SPEC, embed_dims=C, num_heads=4, sca_cfg=dict(embed_dims=16))
    with pytest.raises(ValueError, match='num_levels'):
        LaGSFineStreamLayer(grid=SMALL_GRID_SPEC, embed_dims=C, num_heads=4, sca_cfg=dict(num_levels=3))


def test_cotr_voxel_layer_shares_embed_dims_and_levels_with_its_cross_attention():
    sca_cfg = dict(num_points=2)
    layer = LaGSCOTRVoxelLayer(embed_dims=C, num_heads=4, num_levels=2, dropout=0.2, sca_cfg=sca_cfg)
    assert layer.cross_attn.num_levels == 2 and layer.cross_attn.attn.embed_dims == C
    assert layer.cross_attn.attn.num_points == 2 and layer.cross_attn.attn.dropout.p == 0.2
    with pytest.raises(ValueError, match='embed_dims'):
        LaGSCOTRVoxelLayer(embed_dims=C, num_heads=4, sca_cfg=dict(embed_dims=16))
