"""LSS voxel pooling runs on CUDA with the same result as on CPU (forward and backward), and the
plan (the release's float32 truncation toward zero) assigns every point to the same voxel."""

from __future__ import annotations

import pytest
import torch

from lags.models.view_transformers.lss_voxel_pool import build_pooling_plan, lss_voxel_pool
from lags.structures import GridSpec
from tests.conftest import device_params

GRID_MIN, VOXEL, GRID = (-4.0, -4.0, -1.0), (0.5, 0.5, 0.5), (16, 16, 6)
GRID_SPEC = GridSpec(range=GRID_MIN + (4.0, 4.0, 2.0), voxel_size=VOXEL)  # GRID voxels


def _pool(device, dtype, seed=0, points_dtype=torch.float64):
    gen = torch.Generator().manual_seed(seed)
    bsz, ncam, nbin, h, w, chans = 2, 3, 5, 4, 6, 7
    # ~+-5 m around a grid starting at -4 m: some points in (-1, 0) voxels, kept in voxel 0 by trunc
    points = (torch.rand(bsz, ncam, nbin, h, w, 3, generator=gen, dtype=torch.float64) * 10 - 5).to(
        points_dtype
    )
    depth = torch.rand(bsz, ncam, nbin, h, w, generator=gen, dtype=dtype).to(device).requires_grad_(True)
    context = torch.randn(bsz, ncam, chans, h, w, generator=gen, dtype=dtype).to(device).requires_grad_(True)
    plan = build_pooling_plan(points.to(device), GRID_SPEC)
    assert plan.voxel_index.device.type == torch.device(device).type  # nothing forced to the CPU
    out = lss_voxel_pool(depth, context, plan, chunk_size=50)
    grad = torch.randn(out.shape, generator=gen, dtype=dtype).to(device)
    out.backward(grad)
    return out.detach().cpu(), depth.grad.cpu(), context.grad.cpu(), plan.voxel_index.cpu()


@pytest.mark.parametrize('device', device_params())
@pytest.mark.parametrize('dtype, tol', [(torch.float64, 1e-12), (torch.float32, 1e-5)])
@pytest.mark.parametrize('points_dtype', [torch.float64, torch.float32], ids=['geo64', 'geo32'])
def test_pooling_matches_the_cpu_result(device, dtype, tol, points_dtype):
    expected = _pool('cpu', dtype, points_dtype=points_dtype)
    got = _pool(device, dtype, points_dtype=points_dtype)
    assert got[0].shape == (2, 7, *GRID) and got[0].abs().sum() > 0
    assert torch.equal(got[3], expected[3])  # IEEE division and truncation: the same voxels
    for g, e in zip(got[:3], expected[:3], strict=True):
        torch.testing.assert_close(g, e, rtol=tol, atol=tol)
