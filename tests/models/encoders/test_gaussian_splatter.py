import pytest
import torch

from lags import ops
from lags.models.encoders import GaussianSplatter
from lags.structures import GridSpec

GRID = GridSpec((0.0, 0.0, 0.0, 1.6, 1.6, 0.8), (0.4, 0.4, 0.4))


def gaussians(dtype=torch.float32, g=5, c=4):
    gen = torch.Generator().manual_seed(0)
    means = (torch.rand(1, g, 3, generator=gen) * 1.6).to(dtype)
    scales = (0.2 + 0.3 * torch.rand(1, g, 3, generator=gen)).to(dtype)
    rot = torch.randn(1, g, 4, generator=gen).to(dtype)
    opac = torch.rand(1, g, generator=gen).to(dtype)
    feats = torch.randn(1, g, c, generator=gen).to(dtype)
    return means, scales, rot, opac, feats


def test_splatter_equals_the_op_with_its_geometry():
    splatter = GaussianSplatter(grid=GRID, cutoff=2.5)
    assert splatter.grid is GRID and splatter.grid.shape == (4, 4, 2)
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
    splatter = GaussianSplatter(grid=GRID.to_dict())
    args = [a.bfloat16() for a in gaussians()]
    with torch.autocast('cpu', dtype=torch.bfloat16):
        occ, feat = splatter(*args)
    assert occ.dtype == torch.float32 and feat.dtype == torch.float32


def test_bad_geometry_raises():
    with pytest.raises(ValueError, match='whole, positive number'):
        GaussianSplatter(grid=dict(range=(0.0, 0.0, 0.0, 1.5, 1.6, 0.8), voxel_size=(0.4, 0.4, 0.4)))
    with pytest.raises(TypeError, match='grid'):
        GaussianSplatter(cutoff=3.0)


def test_grid_corner_and_voxel_edges_are_float32_cast_to_the_compute_dtype():
    # Centres at -0.8 + (k + 0.5) * 0.4 in float32 arithmetic cast to float64: a Gaussian on the
    # float32 centre of voxel (0, 0, 0) of this grid has its maximum weight there.
    grid = GridSpec((-3.2, -3.2, -0.8, 3.2, 3.2, 0.8), (0.4, 0.4, 0.4))
    splatter = GaussianSplatter(grid=grid, cutoff=3.0, backend='torch')
    lo32 = torch.tensor(grid.min, dtype=torch.float32)
    vs32 = torch.tensor(grid.voxel_size, dtype=torch.float32)
    args = list(gaussians(torch.float64, g=1))
    args[0] = (lo32.double() + 0.5 * vs32.double()).view(1, 1, 3)
    ref = ops.gaussian_splat(*args, lo32.double(), vs32.double(), grid.shape, cutoff=3.0, backend='torch')
    out = splatter(*args)
    for a, b in zip(out, ref):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert out[0].shape == (1, 16, 16, 4)


def test_backend_is_configurable_and_engines_agree():
    geometry = dict(grid=GRID)
    args = gaussians(torch.float64)
    fused = GaussianSplatter(**geometry, backend='cpp')(*args)
    chunked = GaussianSplatter(**geometry, backend='torch')(*args)
    for a, b in zip(fused, chunked):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-13)
    with pytest.raises(ValueError, match="backend must be one of.*'fused'"):
        GaussianSplatter(**geometry, backend='fused')


def test_defaults_are_the_release_and_options_reach_the_op():
    """No cutoff, cube radius max(1, ceil(3 s / voxel)), eps 1e-8, opacity-0 dropped (vsplat3d)."""
    splatter = GaussianSplatter(grid=GRID)
    assert splatter.options == dict(
        cutoff=None, scale_multiplier=3.0, min_radius=1, weight_eps=1e-8, opacity_threshold=0.0
    )
    args = gaussians(torch.float64)
    lo, vs = torch.zeros(3, dtype=torch.float64), torch.full((3,), 0.4).double()  # float32 buffers
    for options in (dict(cutoff=2.0), dict(weight_eps=0.5), dict(min_radius=2), dict(opacity_threshold=0.5)):
        out = GaussianSplatter(grid=GRID, **options)(*args)
        ref = ops.gaussian_splat(*args, lo, vs, (4, 4, 2), **options)
        for a, b in zip(out, ref):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
    with pytest.raises(ValueError, match='weight_eps'):
        GaussianSplatter(grid=GRID, weight_eps=-1.0)
    with pytest.raises(ValueError, match='cutoff'):
        GaussianSplatter(grid=GRID, cutoff=0.0)
