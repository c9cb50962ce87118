import pytest
import torch
from mmdet3d.registry import MODELS

from lags.models.encoders import GaussianQueryProjection


def test_projection_shapes_and_formula():
    proj = MODELS.build(dict(type='GaussianQueryProjection', in_channels=6, embed_dims=8))
    assert isinstance(proj, GaussianQueryProjection)
    assert sorted(proj.state_dict()) == [
        'layers.0.bias',
        'layers.0.weight',
        'layers.2.bias',
        'layers.2.weight',
    ]
    x = torch.randn(2, 5, 6)
    out = proj(x)
    assert out.shape == (2, 5, 8)
    expected = proj.layers[2](torch.relu(proj.layers[0](x)))
    torch.testing.assert_close(out, expected)
    assert GaussianQueryProjection(6, 8, hidden_dims=3).layers[0].out_features == 3


def test_projection_rejects_bad_input():
    proj = GaussianQueryProjection(6, 8)
    with pytest.raises(ValueError, match=r'expected \(\.\.\., 6\)'):
        proj(torch.randn(2, 5, 7))
    with pytest.raises(ValueError, match='in_channels'):
        GaussianQueryProjection(0, 8)
