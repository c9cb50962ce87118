import math

import pytest
import torch

from lags.models.layers import LaGSFourierPositionalEncoding, fourier_features
from lags.structures import GridSpec

GRID = GridSpec((-2.0, -4.0, 0.0, 2.0, 4.0, 1.0), (0.5, 0.5, 0.25))


def test_fourier_features_match_hand_formula():
    x = torch.tensor([[0.1, 0.5, 0.9], [0.0, 0.25, 1.0]], dtype=torch.float64)
    out = fourier_features(x, num_frequencies=3)
    assert out.shape == (2, 18)
    for n in range(2):
        for k in range(3):
            for a in range(3):
                angle = 2 * math.pi * 2**k * x[n, a].item()
                assert out[n, 3 * k + a].item() == pytest.approx(math.sin(angle), abs=1e-12)
                assert out[n, 9 + 3 * k + a].item() == pytest.approx(math.cos(angle), abs=1e-12)


def test_module_normalises_by_range_before_encoding():
    pe = LaGSFourierPositionalEncoding(grid=GRID, embed_dims=16, num_frequencies=4).double()
    assert pe.grid is GRID
    coords = torch.tensor([[[0.0, 2.0, 0.25], [-2.0, -4.0, 1.0]]], dtype=torch.float64)
    expected01 = torch.tensor([[[0.5, 0.75, 0.25], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    torch.testing.assert_close(pe.normalise(coords), expected01)
    torch.testing.assert_close(pe(coords), pe.mlp(fourier_features(expected01, 4)))
    assert pe(coords).shape == (1, 2, 16)


def test_range_is_float32_then_cast_like_the_float32_model():
    # 5.4 is not a float32 number: a float64 input is normalised with the float32 range cast to
    # float64 (what the float32 model's buffers gave), not with the exact float64 range.
    pe = LaGSFourierPositionalEncoding(grid=dict(range=(-40, -40, -1, 40, 40, 5.4), voxel_size=(0.4,) * 3))
    top = torch.tensor([[[0.0, 0.0, 5.4]]], dtype=torch.float64)
    z_max32 = torch.tensor(5.4, dtype=torch.float32).double()
    expected = (5.4 + 1.0) / (z_max32 + 1.0)
    assert pe.normalise(top)[0, 0, 2].item() == expected.item() != 1.0


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match='range needs 6 values'):
        LaGSFourierPositionalEncoding(grid=dict(range=(0.0, 1.0), voxel_size=(1.0,) * 3))
    with pytest.raises(TypeError, match='grid'):
        LaGSFourierPositionalEncoding(embed_dims=8)
    with pytest.raises(ValueError, match='coords'):
        LaGSFourierPositionalEncoding(grid=GRID, embed_dims=8)(torch.zeros(1, 2, 2))
