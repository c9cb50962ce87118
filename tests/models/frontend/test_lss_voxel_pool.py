"""Voxel pooling: float64 reference, gradcheck, truncation toward zero, dropped points, layout, errors."""

import itertools

import pytest
import torch

from lags.models.view_transformers import build_pooling_plan, lss_voxel_pool, voxel_coords
from lags.structures import GridSpec

GRID_MIN = (-1.0, -2.0, 0.0)
VOXEL = (0.5, 1.0, 0.25)
GRID = (4, 3, 2)  # covers x [-1, 1), y [-2, 1), z [0, 0.5)
GRID_SPEC = GridSpec(range=GRID_MIN + (1.0, 1.0, 0.5), voxel_size=VOXEL)


def _random_case(seed: int, bsz=2, ncam=2, nbin=3, h=2, w=3, chans=4):
    gen = torch.Generator().manual_seed(seed)
    lo = torch.tensor([-1.4, -2.6, -0.2], dtype=torch.float64)
    hi = torch.tensor([1.4, 1.6, 0.7], dtype=torch.float64)  # ~half of the points fall outside
    points = lo + (hi - lo) * torch.rand(bsz, ncam, nbin, h, w, 3, generator=gen, dtype=torch.float64)
    depth = torch.rand(bsz, ncam, nbin, h, w, generator=gen, dtype=torch.float64)
    context = torch.randn(bsz, ncam, chans, h, w, generator=gen, dtype=torch.float64)
    return points, depth, context


def _reference(points, depth, context):
    """Dense loop over every pseudo point, float64; the release's index: int() truncates toward 0."""
    bsz, ncam, nbin, h, w, _ = points.shape
    out = torch.zeros(bsz, context.shape[2], *GRID, dtype=torch.float64)
    for b, n, k, r, c in itertools.product(range(bsz), range(ncam), range(nbin), range(h), range(w)):
        p = points[b, n, k, r, c].tolist()
        idx = [int((p[a] - GRID_MIN[a]) / VOXEL[a]) for a in range(3)]
        if all(0 <= idx[a] < GRID[a] for a in range(3)):
            out[b, :, idx[0], idx[1], idx[2]] += depth[b, n, k, r, c] * context[b, n, :, r, c]
    return out


@pytest.mark.parametrize('chunk_size', [1, 7, 65536])
def test_pool_matches_dense_reference(chunk_size):
    points, depth, context = _random_case(0)
    plan = build_pooling_plan(points, GRID_SPEC)
    out = lss_voxel_pool(depth, context, plan, chunk_size=chunk_size)
    ref = _reference(points, depth, context)
    assert out.shape == ref.shape == (2, 4, *GRID)
    torch.testing.assert_close(out, ref, atol=1e-12, rtol=0)
    # Some points are dropped, some kept, and several share a voxel (the sum matters).
    total = points.shape[0] * points.shape[1] * points.shape[2] * points.shape[3] * points.shape[4]
    assert 0 < plan.num_points < total
    assert plan.voxel_index.unique().numel() < plan.num_points
    assert bool((plan.voxel_index[1:] >= plan.voxel_index[:-1]).all())


def test_pool_gradcheck():
    points, depth, context = _random_case(1, bsz=1, ncam=2, nbin=3, h=2, w=2, chans=3)
    plan = build_pooling_plan(points, GRID_SPEC)
    depth.requires_grad_(True)
    context.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda d, c: lss_voxel_pool(d, c, plan, chunk_size=3), (depth, context))


@pytest.mark.parametrize('rounding', ['trunc', 'floor'])
def test_grid_faces_and_batches(rounding):
    """Lower faces belong to the voxel, upper grid faces are outside; batches stay apart. The
    release truncates toward zero: up to one voxel below the lower faces lands in voxel 0 (the
    ``floor`` option drops it)."""
    pts = torch.tensor(
        [
            [GRID_MIN[0], GRID_MIN[1], GRID_MIN[2]],  # corner voxel (0, 0, 0)
            [1.0, 0.0, 0.1],  # x on the upper face: dropped
            [0.99, 0.99, 0.49],  # last voxel (3, 2, 1)
            [-1.01, 0.0, 0.1],  # x 0.02 voxel below the grid: trunc -> voxel (0, 2, 0); floor -> dropped
            [-1.6, 0.0, 0.1],  # x 1.2 voxels below: dropped, not clamped to 0
        ],
        dtype=torch.float64,
    )
    points = torch.stack([pts, pts.flip(0)]).view(2, 1, 1, 1, 5, 3)
    plan = build_pooling_plan(points, GRID_SPEC, rounding=rounding)
    depth = torch.ones(2, 1, 1, 1, 5, dtype=torch.float64)
    context = torch.arange(1.0, 11.0, dtype=torch.float64).view(2, 1, 1, 1, 5)
    out = lss_voxel_pool(depth, context, plan)[:, 0]
    expected = torch.zeros(2, *GRID, dtype=torch.float64)
    expected[0, 0, 0, 0], expected[0, 3, 2, 1] = 1.0, 3.0
    expected[1, 0, 0, 0], expected[1, 3, 2, 1] = 10.0, 8.0
    if rounding == 'trunc':
        expected[0, 0, 2, 0], expected[1, 0, 2, 0] = 4.0, 7.0
    torch.testing.assert_close(out, expected, atol=0, rtol=0)


def test_voxel_coords_truncate_in_the_points_dtype():
    """(p - min) / size in the points' dtype, then truncation: -0.5 voxel -> 0, -1.0 -> -1 (dropped)."""
    pts = torch.tensor([[-1.25, -2.0, 0.0], [-1.5, -2.5, -0.125], [0.74, 0.99, 0.49]])
    coords, inside = voxel_coords(pts, GRID_MIN, VOXEL, GRID)
    assert coords.tolist() == [[0, 0, 0], [-1, 0, 0], [3, 2, 1]] and inside.tolist() == [True, False, True]
    coords, inside = voxel_coords(pts, GRID_MIN, VOXEL, GRID, rounding='floor')
    assert coords.tolist() == [[-1, 0, 0], [-1, -1, -1], [3, 2, 1]] and inside.tolist() == [
        False,
        False,
        True,
    ]
    with pytest.raises(ValueError, match='rounding'):
        voxel_coords(pts, GRID_MIN, VOXEL, GRID, rounding='round')
    with pytest.raises(ValueError, match='floating'):
        voxel_coords(pts.long(), GRID_MIN, VOXEL, GRID)


def test_output_layout_and_float32():
    points, depth, context = _random_case(2)
    plan = build_pooling_plan(points, GRID_SPEC)
    out = lss_voxel_pool(depth.float(), context.float(), plan)
    assert out.dtype == torch.float32
    assert out.is_contiguous(memory_format=torch.channels_last_3d)
    torch.testing.assert_close(
        out.double(), _reference(points, depth.float().double(), context.float().double())
    )


def test_pool_rejects_bad_input():
    points, depth, context = _random_case(3)
    plan = build_pooling_plan(points, GRID_SPEC)
    with pytest.raises(ValueError, match='pooling plan was built for'):
        lss_voxel_pool(depth[:, :, :2], context, plan)
    with pytest.raises(ValueError, match='context must have shape'):
        lss_voxel_pool(depth, context[..., :2], plan)
    with pytest.raises(ValueError, match='unknown'):
        lss_voxel_pool(depth, context, plan, impl='cuda_fused')
    with pytest.raises(ValueError, match='dtypes differ'):
        lss_voxel_pool(depth.float(), context, plan)
    with pytest.raises(ValueError, match=r'\(B, N, D, h, w, 3\)'):
        build_pooling_plan(points[..., :2], GRID_SPEC)
