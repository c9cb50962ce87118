import pytest
import torch

from lags import ops
from lags.models.encoders import GaussianSplatter


def gaussians(dtype=torch.float32, g=5, c=4):
    gen = torch.Generator().manual_seed(0)
    means = (torch.rand(1, g, 3, generator=gen) * 1.6).to(dtype)
    scales = (0.2 + 0.3 * torch.rand(1, g, 3, generator=gen)).to(dtype)
    rot = torch.randn(1, g, 4, generator=gen).to(dtype)
    opac = torch.rand(1, g, generator=gen).to(dtype)
    feats = torch.randn(1, g, c, generator=gen).to(dtype)
    return means, scales, rot, opac, feats


def test_splatter_equals_the_op_with_its_geometry():
    splatter = GaussianSplatter(
        occ_range=(0.0, 0.0, 0.0, 1.6, 1.6, 0.8), voxel_size=(0.4, 0.4, 0.4), cutoff=2.5
    )
    assert splatter.grid_shape == (4, 4, 2)
    args = gaussians(torch.float64)
    occ, feat = splatter(*args)
    ref_occ, ref_feat = ops.gaussian_splat(
        *args,
        torch.zeros(3, dtype=torch.float64),
        torch.full((3,), 0.4, dtype=torch.float64),
        (4, 4, 2),
        cutoff=2.5,
    )
    torch.testing.assert_close(occ, ref_occ)
    torch.testing.assert_close(feat, ref_feat)
    assert occ.dtype == torch.float64 and feat.shape == (1, 4, 4, 4, 2)
    assert occ.max() > 0


def test_splatter_runs_in_float32_under_bf16_autocast():
    splatter = GaussianSplatter(occ_range=(0.0, 0.0, 0.0, 1.6, 1.6, 0.8))
    args = [a.bfloat16() for a in gaussians()]
    with torch.autocast('cpu', dtype=torch.bfloat16):
        occ, feat = splatter(*args)
    assert occ.dtype == torch.float32 and feat.dtype == torch.float32


def test_bad_geometry_raises():
    with pytest.raises(ValueError, match='whole number'):
        GaussianSplatter(occ_range=(0.0, 0.0, 0.0, 1.5, 1.6, 0.8), voxel_size=(0.4, 0.4, 0.4))


def test_backend_is_configurable_and_engines_agree():
    geometry = dict(occ_range=(0.0, 0.0, 0.0, 1.6, 1.6, 0.8), voxel_size=(0.4, 0.4, 0.4))
    args = gaussians(torch.float64)
    fused = GaussianSplatter(**geometry, backend='cpp')(*args)
    chunked = GaussianSplatter(**geometry, backend='torch')(*args)
    for a, b in zip(fused, chunked):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-13)
    with pytest.raises(ValueError, match="backend must be one of.*'fused'"):
        GaussianSplatter(**geometry, backend='fused')
