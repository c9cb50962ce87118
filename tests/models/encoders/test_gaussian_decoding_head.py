import pytest
import torch

from lags.models.encoders import GaussianDecodingHead
from lags.structures import GridSpec

RANGE = (-4.0, -4.0, -1.0, 4.0, 4.0, 1.0)
GRID = GridSpec(RANGE, (0.5, 0.5, 0.5))


def test_decoding_formulas():
    torch.manual_seed(0)
    head = GaussianDecodingHead(
        grid=GRID, embed_dims=16, feat_channels=8, num_sem_classes=5, scale_range=(0.5, 2.0)
    )
    assert head.grid is GRID
    head = head.double()
    torch.nn.init.normal_(head.offset.weight)
    q = torch.randn(2, 7, 16, dtype=torch.float64)
    lo, hi = torch.tensor(RANGE[:3], dtype=torch.float64), torch.tensor(RANGE[3:], dtype=torch.float64)
    coords = lo + (hi - lo) * (0.05 + 0.9 * torch.rand(2, 7, 3, dtype=torch.float64))
    out = head(q, coords)
    x = head.norm(q)
    c01 = (coords - lo) / (hi - lo)
    expected = lo + (hi - lo) / (1 + torch.exp(-(head.offset(x) + torch.log(c01 / (1 - c01)))))
    torch.testing.assert_close(out['means'], expected)
    torch.testing.assert_close(out['scales'], 0.5 + 1.5 * torch.sigmoid(head.scale(x)))
    torch.testing.assert_close(out['rotations'].norm(dim=-1), torch.ones(2, 7, dtype=torch.float64))
    assert out['opacities'].shape == (2, 7) and ((out['opacities'] > 0) & (out['opacities'] < 1)).all()
    assert out['features'].shape == (2, 7, 8) and out['semantic_logits'].shape == (2, 7, 5)


def test_initial_gaussians_sit_on_their_voxel_with_identity_rotation():
    head = GaussianDecodingHead(grid=GRID.to_dict(), embed_dims=16)
    coords = torch.tensor([[[0.2, -3.8, 0.9], [1.0, 1.0, -0.6]]])
    out = head(torch.randn(1, 2, 16), coords)
    torch.testing.assert_close(out['means'], coords, atol=1e-3, rtol=0)
    torch.testing.assert_close(out['rotations'], torch.tensor([1.0, 0, 0, 0]).expand(1, 2, 4))
    assert ((out['scales'] >= 0.1) & (out['scales'] <= 1.5)).all()


def test_bad_scale_range_raises():
    with pytest.raises(ValueError, match='scale_range'):
        GaussianDecodingHead(grid=GRID, scale_range=(2.0, 1.0))
    with pytest.raises(TypeError, match='grid'):
        GaussianDecodingHead(embed_dims=16)


def test_centres_stay_inside_the_grid_and_range_is_cast_from_float32():
    # Large offsets saturate the sigmoid: means reach the grid faces, never beyond. z_max = 5.4 is
    # not a float32 number; a float64 input sees the float32 range cast up (as the model's buffers
    # did), so the top face is float32(5.4) in float64.
    grid = GridSpec((-40.0, -40.0, -1.0, 40.0, 40.0, 5.4), (0.4, 0.4, 0.4))
    head = GaussianDecodingHead(grid=grid, embed_dims=4).double()
    torch.nn.init.constant_(head.offset.bias, 1e3)
    out = head(torch.randn(1, 1, 4, dtype=torch.float64), torch.zeros(1, 1, 3, dtype=torch.float64))
    top = torch.tensor([40.0, 40.0, 5.4], dtype=torch.float32).double()
    torch.testing.assert_close(out['means'][0, 0], top, rtol=0, atol=0)
