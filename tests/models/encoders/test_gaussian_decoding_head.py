"""GaussianDecodingHead: the released MLP layout, its decoding formulas, ``coord_frame``,
``feature_query``, the float32 range and the bad-option errors."""

import math

import pytest
import torch
from mmdet3d.registry import MODELS

from lags.models.encoders import GaussianDecodingHead
from lags.models.layers import LaGSQueryMLP
from lags.structures import GridSpec

RANGE = (-4.0, -4.0, -1.0, 4.0, 4.0, 1.0)
GRID = GridSpec(RANGE, (0.5, 0.5, 0.5))


def _head(**kwargs):
    cfg = dict(grid=GRID, embed_dims=16, feat_channels=8, num_sem_classes=5, scale_range=(0.5, 2.0))
    cfg.update(kwargs)
    return GaussianDecodingHead(**cfg)


def test_mlp_layout_and_keys():
    head = _head()
    assert head.grid is GRID
    keys = set(head.state_dict())
    for name, out, norm in (
        ('semantic_decoder', 5, True),
        ('geometry_decoder', 11, False),
        ('feature_decoder', 8, True),
    ):
        mlp = getattr(head, name)
        assert [type(m).__name__ for m in mlp] == [
            'Linear',
            'LayerNorm' if norm else 'Identity',
            'ReLU',
            'Linear',
            'LayerNorm' if norm else 'Identity',
            'ReLU',
            'Linear',
        ]
        assert mlp[-1].out_features == out
        expected = {
            f'{name}.{i}.{p}' for i in ((0, 1, 3, 4, 6) if norm else (0, 3, 6)) for p in ('weight', 'bias')
        }
        assert {k for k in keys if k.startswith(name + '.')} == expected
    # the three decoders are the whole head (the former single-linear layout is gone)
    assert {k.split('.')[0] for k in keys} == {'semantic_decoder', 'geometry_decoder', 'feature_decoder'}
    assert len(LaGSQueryMLP(4, 3, 0, True)) == 1


def test_semantic_prior_initialises_the_last_bias():
    head = _head()
    torch.testing.assert_close(head.semantic_decoder[-1].bias, torch.full((5,), -math.log(99.0)))
    default = _head(semantic_prior=None)
    assert not torch.allclose(default.semantic_decoder[-1].bias, torch.full((5,), -math.log(99.0)))


def test_decoding_formulas():
    torch.manual_seed(0)
    head = _head().double()
    q = torch.randn(2, 7, 16, dtype=torch.float64)
    c01 = 0.05 + 0.9 * torch.rand(2, 7, 3, dtype=torch.float64)
    lo, hi = torch.tensor(RANGE[:3], dtype=torch.float64), torch.tensor(RANGE[3:], dtype=torch.float64)
    out = head(q, lo + (hi - lo) * c01)
    raw = head.geometry_decoder(q)
    expected_means = lo + (hi - lo) * torch.sigmoid(raw[..., :3] + torch.log(c01 / (1 - c01)))
    torch.testing.assert_close(out['means'], expected_means)
    torch.testing.assert_close(out['scales'], 0.5 + 1.5 * torch.sigmoid(raw[..., 3:6]))
    torch.testing.assert_close(out['rotations'], torch.nn.functional.normalize(raw[..., 6:10], dim=-1))
    torch.testing.assert_close(out['rotations'].norm(dim=-1), torch.ones(2, 7, dtype=torch.float64))
    torch.testing.assert_close(out['opacities'], torch.sigmoid(raw[..., 10]))
    torch.testing.assert_close(out['semantic_logits'], head.semantic_decoder(q))
    torch.testing.assert_close(out['features'], head.feature_decoder(q))
    assert out['opacities'].shape == (2, 7) and out['features'].shape == (2, 7, 8)
    assert ((out['scales'] >= 0.5) & (out['scales'] <= 2.0)).all()


def test_zero_offset_keeps_the_voxel_centre():
    head = _head()
    torch.nn.init.zeros_(head.geometry_decoder[-1].weight)
    torch.nn.init.zeros_(head.geometry_decoder[-1].bias)
    coords = torch.tensor([[[0.2, -3.8, 0.9], [1.0, 1.0, -0.6]]])
    out = head(torch.randn(1, 2, 16), coords)
    torch.testing.assert_close(out['means'], coords, atol=1e-5, rtol=0)


def test_unit_coords_equal_metre_coords():
    torch.manual_seed(1)
    metres = GaussianDecodingHead(grid=GRID, embed_dims=16).double()
    unit = GaussianDecodingHead(grid=GRID, embed_dims=16, coord_frame='unit').double()
    unit.load_state_dict(metres.state_dict(), strict=True)
    q = torch.randn(1, 9, 16, dtype=torch.float64)
    c01 = 0.05 + 0.9 * torch.rand(1, 9, 3, dtype=torch.float64)
    out_m = metres(q, GRID.denormalise(c01))
    out_u = unit(q, c01)
    for key in out_m:
        torch.testing.assert_close(out_u[key], out_m[key])


def test_feature_query_only_changes_the_features():
    torch.manual_seed(2)
    head = GaussianDecodingHead(grid=GRID, embed_dims=16, feat_channels=8)
    q, q_last = torch.randn(2, 1, 5, 16).unbind(0)
    coords = GRID.denormalise(torch.rand(1, 5, 3) * 0.9 + 0.05)
    plain, mixed, last = head(q, coords), head(q, coords, feature_query=q_last), head(q_last, coords)
    for key in plain:
        if key == 'features':
            torch.testing.assert_close(mixed[key], last[key])
            assert not torch.allclose(mixed[key], plain[key])
        else:
            torch.testing.assert_close(mixed[key], plain[key])


def test_centres_stay_inside_the_grid_and_range_is_cast_from_float32():
    # Large offsets saturate the sigmoid: means reach the grid faces, never beyond. z_max = 5.4 is
    # not a float32 number; a float64 input sees the float32 range cast up (as the model's buffers
    # did), so the top face is float32(5.4) in float64.
    grid = GridSpec((-40.0, -40.0, -1.0, 40.0, 40.0, 5.4), (0.4, 0.4, 0.4))
    head = GaussianDecodingHead(grid=grid, embed_dims=4).double()
    torch.nn.init.zeros_(head.geometry_decoder[-1].weight)
    torch.nn.init.constant_(head.geometry_decoder[-1].bias[:3], 1e3)
    out = head(torch.randn(1, 1, 4, dtype=torch.float64), torch.zeros(1, 1, 3, dtype=torch.float64))
    top = torch.tensor([40.0, 40.0, 5.4], dtype=torch.float32).double()
    torch.testing.assert_close(out['means'][0, 0], top, rtol=0, atol=0)
    exact = GaussianDecodingHead(grid=grid, embed_dims=4, range_in_float32=False).double()
    exact.load_state_dict(head.state_dict())
    out = exact(torch.randn(1, 1, 4, dtype=torch.float64), torch.zeros(1, 1, 3, dtype=torch.float64))
    torch.testing.assert_close(out['means'][0, 0, 2], torch.tensor(5.4, dtype=torch.float64), rtol=0, atol=0)


def test_bad_options_and_shapes_raise():
    with pytest.raises(TypeError, match='decoder'):
        GaussianDecodingHead(grid=GRID, decoder='linear')  # the compact layout is retired
    with pytest.raises(ValueError, match='scale_range'):
        GaussianDecodingHead(grid=GRID, scale_range=(2.0, 1.0))
    with pytest.raises(TypeError, match='grid'):
        GaussianDecodingHead(embed_dims=16)
    with pytest.raises(ValueError, match='coord_frame'):
        GaussianDecodingHead(grid=GRID, coord_frame='voxels')
    with pytest.raises(ValueError, match='semantic_prior'):
        _head(semantic_prior=1.5)
    with pytest.raises(ValueError, match='num_hidden_layers'):
        _head(num_hidden_layers=-1)
    head = _head()
    with pytest.raises(ValueError, match='coords must be'):
        head(torch.randn(1, 4, 16), torch.rand(1, 3, 3))
    with pytest.raises(ValueError, match='feature_query'):
        head(torch.randn(1, 4, 16), torch.rand(1, 4, 3), feature_query=torch.randn(1, 3, 16))


def test_built_from_config():
    head = MODELS.build(
        dict(type='GaussianDecodingHead', grid=GRID.to_dict(), embed_dims=16, coord_frame='unit')
    )
    assert isinstance(head, GaussianDecodingHead) and head.coord_frame == 'unit'
