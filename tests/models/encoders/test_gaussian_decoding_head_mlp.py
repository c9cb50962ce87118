"""The released layout of GaussianDecodingHead (``decoder='mlp'``), ``coord_frame``, ``feature_query``."""

import math

import pytest
import torch
from mmdet3d.registry import MODELS

from lags.models.encoders import GaussianDecodingHead
from lags.models.layers import LaGSQueryMLP
from lags.structures import GridSpec

RANGE = (-4.0, -4.0, -1.0, 4.0, 4.0, 1.0)
GRID = GridSpec(RANGE, (0.5, 0.5, 0.5))


def _mlp_head(**kwargs):
    cfg = dict(grid=GRID, embed_dims=16, feat_channels=8, num_sem_classes=5, scale_range=(0.5, 2.0))
    cfg.update(kwargs)
    return GaussianDecodingHead(decoder='mlp', **cfg)


def test_mlp_layout_and_keys():
    head = _mlp_head()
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
    assert not hasattr(head, 'norm') and not hasattr(head, 'offset')
    assert len(LaGSQueryMLP(4, 3, 0, True)) == 1


def test_semantic_prior_initialises_the_last_bias():
    head = _mlp_head()
    torch.testing.assert_close(head.semantic_decoder[-1].bias, torch.full((5,), -math.log(99.0)))
    default = _mlp_head(semantic_prior=None)
    assert not torch.allclose(default.semantic_decoder[-1].bias, torch.full((5,), -math.log(99.0)))


def test_mlp_decoding_formulas():
    torch.manual_seed(0)
    head = _mlp_head().double()
    q = torch.randn(2, 7, 16, dtype=torch.float64)
    c01 = 0.05 + 0.9 * torch.rand(2, 7, 3, dtype=torch.float64)
    lo, hi = torch.tensor(RANGE[:3], dtype=torch.float64), torch.tensor(RANGE[3:], dtype=torch.float64)
    out = head(q, lo + (hi - lo) * c01)
    raw = head.geometry_decoder(q)
    expected_means = lo + (hi - lo) * torch.sigmoid(raw[..., :3] + torch.log(c01 / (1 - c01)))
    torch.testing.assert_close(out['means'], expected_means)
    torch.testing.assert_close(out['scales'], 0.5 + 1.5 * torch.sigmoid(raw[..., 3:6]))
    torch.testing.assert_close(out['rotations'], torch.nn.functional.normalize(raw[..., 6:10], dim=-1))
    torch.testing.assert_close(out['opacities'], torch.sigmoid(raw[..., 10]))
    torch.testing.assert_close(out['semantic_logits'], head.semantic_decoder(q))
    torch.testing.assert_close(out['features'], head.feature_decoder(q))
    assert out['opacities'].shape == (2, 7) and out['features'].shape == (2, 7, 8)


@pytest.mark.parametrize('decoder', ['linear', 'mlp'])
def test_unit_coords_equal_metre_coords(decoder):
    torch.manual_seed(1)
    metres = GaussianDecodingHead(grid=GRID, embed_dims=16, decoder=decoder).double()
    unit = GaussianDecodingHead(grid=GRID, embed_dims=16, decoder=decoder, coord_frame='unit').double()
    unit.load_state_dict(metres.state_dict(), strict=True)
    if decoder == 'linear':
        torch.nn.init.normal_(metres.offset.weight)
        unit.load_state_dict(metres.state_dict(), strict=True)
    q = torch.randn(1, 9, 16, dtype=torch.float64)
    c01 = 0.05 + 0.9 * torch.rand(1, 9, 3, dtype=torch.float64)
    out_m = metres(q, GRID.denormalise(c01))
    out_u = unit(q, c01)
    for key in out_m:
        torch.testing.assert_close(out_u[key], out_m[key])


@pytest.mark.parametrize('decoder', ['linear', 'mlp'])
def test_feature_query_only_changes_the_features(decoder):
    torch.manual_seed(2)
    head = GaussianDecodingHead(grid=GRID, embed_dims=16, feat_channels=8, decoder=decoder)
    q, q_last = torch.randn(2, 1, 5, 16).unbind(0)
    coords = GRID.denormalise(torch.rand(1, 5, 3) * 0.9 + 0.05)
    plain, mixed, last = head(q, coords), head(q, coords, feature_query=q_last), head(q_last, coords)
    for key in plain:
        if key == 'features':
            torch.testing.assert_close(mixed[key], last[key])
            assert not torch.allclose(mixed[key], plain[key])
        else:
            torch.testing.assert_close(mixed[key], plain[key])


def test_bad_options_and_shapes_raise():
    with pytest.raises(ValueError, match='decoder'):
        GaussianDecodingHead(grid=GRID, decoder='conv')
    with pytest.raises(ValueError, match='coord_frame'):
        GaussianDecodingHead(grid=GRID, coord_frame='voxels')
    with pytest.raises(ValueError, match='semantic_prior'):
        _mlp_head(semantic_prior=1.5)
    with pytest.raises(ValueError, match='num_hidden_layers'):
        _mlp_head(num_hidden_layers=-1)
    head = _mlp_head()
    with pytest.raises(ValueError, match='coords must be'):
        head(torch.randn(1, 4, 16), torch.rand(1, 3, 3))
    with pytest.raises(ValueError, match='feature_query'):
        head(torch.randn(1, 4, 16), torch.rand(1, 4, 3), feature_query=torch.randn(1, 3, 16))


def test_built_from_config():
    head = MODELS.build(
        dict(
            type='GaussianDecodingHead', grid=GRID.to_dict(), embed_dims=16, decoder='mlp', coord_frame='unit'
        )
    )
    assert isinstance(head, GaussianDecodingHead) and head.coord_frame == 'unit'
