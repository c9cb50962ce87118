"""LSS voxel pooling runs on CUDA with the same result as on CPU (forward and backward)."""

from __future__ import annotations

import pytest
import torch

from lags.models.view_transformers.lss_voxel_pool import build_pooling_plan, lss_voxel_pool
from tests.conftest import device_params

GRID_MIN, VOXEL, GRID = (-4.0, -4.0, -1.0), (0.5, 0.5, 0.5), (16, 16, 6)


def _pool(device, dtype, seed=0):
    gen = torch.Generator().manual_seed(seed)
    bsz, ncam, nbin, h, w, chans = 2, 3, 5, 4, 6, 7
    points = torch.rand(bsz, ncam, nbin, h, w, 3, generator=gen, dtype=torch.float64) * 10 - 5
    depth = torch.rand(bsz, ncam, nbin, h, w, generator=gen, dtype=dtype).to(device).requires_grad_(True)
    context = torch.randn(bsz, ncam, chans, h, w, generator=gen, dtype=dtype).to(device).requires_grad_(True)
    plan = build_pooling_plan(points.to(device), GRID_MIN, VOXEL, GRID)
    assert plan.voxel_index.device.type == torch.device(device).type  # nothing forced to the CPU
    out = lss_voxel_pool(depth, context, plan, chunk_size=50)
    grad = torch.randn(out.shape, generator=gen, dtype=dtype).to(device)
    out.backward(grad)
    return out.detach().cpu(), depth.grad.cpu(), context.grad.cpu()


@pytest.mark.parametrize('device', device_params())
@pytest.mark.parametrize('dtype, tol', [(torch.float64, 1e-12), (torch.float32, 1e-5)])
def test_pooling_matches_the_cpu_result(device, dtype, tol):
    expected = _pool('cpu', dtype)
    got = _pool(device, dtype)
    assert got[0].shape == (2, 7, *GRID) and got[0].abs().sum() > 0
    for g, e in zip(got, expected, strict=True):
        torch.testing.assert_close(g, e, rtol=tol, atol=tol)
