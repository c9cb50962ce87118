"""gaussian_splat against a dense float64 evaluation of the paper's eqs. (1)-(2).

Every test runs on both engines: the chunked PyTorch path and the fused CPU kernel.
"""

from __future__ import annotations

import importlib
import inspect
import math

import pytest
import torch
from scipy.spatial.transform import Rotation

from lags.ops import gaussian_splat
from lags.ops.cpu_kernels import BACKEND_ENV, load_splat_kernel
from lags.ops.gaussian_splat import cube_footprint, gaussian_precision, tight_footprint

F64 = torch.float64
#: The op's module (``lags.ops.gaussian_splat`` the attribute is the function), for its constants.
gs_module = importlib.import_module('lags.ops.gaussian_splat')
GRID_MIN = (-1.0, -0.5, 0.2)
VOXEL = (0.3, 0.25, 0.35)
SHAPE = (7, 6, 5)


@pytest.fixture(autouse=True, params=['torch', 'cpp'])
def splat_backend(request, monkeypatch):
    """Runs the test with LAGS_SPLAT_BACKEND set to each engine ('cpp' must build here)."""
    if request.param == 'cpp':
        load_splat_kernel(required=True)
    monkeypatch.setenv(BACKEND_ENV, request.param)
    return request.param


def _hamilton(p, q):
    pw, px, py, pz = p.unbind(-1)
    qw, qx, qy, qz = q.unbind(-1)
    return torch.stack(
        (
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ),
        -1,
    )


def rotation_by_conjugation(quat):
    """(G, 4) (w, x, y, z) -> (G, 3, 3): column k is the basis vector e_k rotated as q e_k q* / |q|^2."""
    conj = quat * torch.tensor([1.0, -1.0, -1.0, -1.0], dtype=quat.dtype)
    cols = []
    for k in range(3):
        e_k = torch.zeros(4, dtype=quat.dtype)
        e_k[k + 1] = 1.0
        cols.append(
            _hamilton(_hamilton(quat, e_k.expand_as(quat)), conj)[:, 1:] / quat.square().sum(-1, keepdim=True)
        )
    return torch.stack(cols, -1)


def test_reference_rotation_agrees_with_scipy():
    quat = 3.0 * torch.randn(6, 4, generator=torch.Generator().manual_seed(13), dtype=F64)
    expected = Rotation.from_quat(quat[:, [1, 2, 3, 0]].numpy()).as_matrix()
    torch.testing.assert_close(rotation_by_conjugation(quat), torch.tensor(expected))


def release_cubes(means, scales, grid_min, voxel_size, grid_shape, scale_multiplier=3.0, min_radius=1):
    """(B, G, 3) centre voxels and (B, G) radii of the release's cubes, in float32 (aggregate.cu)."""
    f32 = torch.float32
    gmin, vsize = torch.tensor(grid_min, dtype=f32), torch.tensor(voxel_size, dtype=f32)
    upper = torch.tensor(grid_shape) - 1
    centre = torch.trunc((means.detach().to(f32) - gmin) / vsize).long().clamp(min=0)
    centre = torch.minimum(centre, upper)
    radius = torch.ceil((scales.detach().to(f32) * scale_multiplier / vsize).max(-1).values).long()
    return centre, radius.clamp(min=min_radius)


def dense_reference(
    means, scales, rotations, opacities, features, grid_min, voxel_size, grid_shape, cutoff=None, *,
    scale_multiplier=3.0, min_radius=1, weight_eps=1e-8, opacity_threshold=0.0,
):  # fmt: skip
    """The release's splat over all Gaussians x all voxel centres, float64 (see the op's docstring).

    Every voxel of a Gaussian's cube counts (optionally only those with ``q <= cutoff**2``), the
    weight is the opacity times the normalised PDF, the feature average is 0 where the weight sum is
    <= ``weight_eps``, Gaussians with opacity <= ``opacity_threshold`` are dropped. The rotation
    comes from quaternion conjugation (checked against scipy below), the covariance is inverted and
    its determinant taken numerically, so nothing is shared with the op's own algebra.
    """
    bsz = means.shape[0]
    idx = torch.stack(torch.meshgrid(*[torch.arange(n) for n in grid_shape], indexing='ij'), -1).reshape(
        -1, 3
    )
    centres = torch.tensor(grid_min, dtype=F64) + (idx.to(F64) + 0.5) * torch.tensor(voxel_size, dtype=F64)
    cube_centre, cube_radius = release_cubes(
        means, scales, grid_min, voxel_size, grid_shape, scale_multiplier, min_radius
    )
    occs, feats = [], []
    for b in range(bsz):
        rot = rotation_by_conjugation(rotations[b])
        cov = rot @ torch.diag_embed(scales[b].square()) @ rot.transpose(1, 2)
        diff = centres[None] - means[b][:, None]  # (G, V, 3)
        maha = torch.einsum('gva,gab,gvb->gv', diff, torch.linalg.inv(cov), diff)
        in_cube = ((idx[None] - cube_centre[b][:, None]).abs() <= cube_radius[b][:, None, None]).all(-1)
        reach = in_cube & (opacities[b] > opacity_threshold)[:, None]
        if cutoff is not None:
            reach = reach & (maha <= cutoff**2)
        gauss = torch.exp(-0.5 * maha) * reach
        pdf = gauss / ((2 * math.pi) ** 1.5 * torch.linalg.det(cov).sqrt())[:, None]
        occ = 1 - torch.prod(1 - gauss, 0)
        weight = opacities[b][:, None] * pdf  # (G, V)
        numer, denom = weight.t() @ features[b], weight.sum(0)
        valid = denom > weight_eps
        avg = torch.where(valid[:, None], numer / torch.where(valid, denom, 1.0)[:, None], 0.0)
        occs.append(occ.view(grid_shape))
        feats.append((occ[:, None] * avg).t().reshape(-1, *grid_shape))
    return torch.stack(occs), torch.stack(feats)


def random_gaussians(bsz, num, channels, seed, dtype=F64, spill=0.3):
    """Anisotropic, rotated Gaussians around the grid, some partly or wholly outside."""
    gen = torch.Generator().manual_seed(seed)
    extent = torch.tensor(SHAPE, dtype=F64) * torch.tensor(VOXEL, dtype=F64)
    lo = torch.tensor(GRID_MIN, dtype=F64) - spill
    means = lo + torch.rand(bsz, num, 3, generator=gen, dtype=F64) * (extent + 2 * spill)
    scales = 0.08 + 0.45 * torch.rand(bsz, num, 3, generator=gen, dtype=F64)
    rotations = 3.0 * torch.randn(bsz, num, 4, generator=gen, dtype=F64)  # not normalised
    opacities = torch.rand(bsz, num, generator=gen, dtype=F64)
    features = torch.randn(bsz, num, channels, generator=gen, dtype=F64)
    return [t.to(dtype) for t in (means, scales, rotations, opacities, features)]


def test_matches_dense_reference_float64():
    inputs = random_gaussians(2, 14, 5, seed=0)
    inputs[0][0, 0] = torch.tensor([-3.0, 5.0, 9.0], dtype=F64)  # wholly outside the grid
    occ, feat = gaussian_splat(*inputs, GRID_MIN, VOXEL, SHAPE)
    ref_occ, ref_feat = dense_reference(*inputs, GRID_MIN, VOXEL, SHAPE)
    assert occ.shape == (2, *SHAPE) and feat.shape == (2, 5, *SHAPE)
    assert occ.dtype == F64 and feat.dtype == F64
    torch.testing.assert_close(occ, ref_occ, rtol=0, atol=1e-12)
    torch.testing.assert_close(feat, ref_feat, rtol=0, atol=1e-12)
    # The case is not degenerate: the cubes' tails beyond 3 sigma matter.
    cut_occ, _ = dense_reference(*inputs, GRID_MIN, VOXEL, SHAPE, cutoff=3.0)
    assert (ref_occ - cut_occ).abs().max() > 1e-3
    # On a larger grid many voxels are reached by no cube.
    big = tuple(3 * n for n in SHAPE)
    occ, feat = gaussian_splat(*inputs, GRID_MIN, VOXEL, big)
    ref_occ, ref_feat = dense_reference(*inputs, GRID_MIN, VOXEL, big)
    torch.testing.assert_close(occ, ref_occ, rtol=0, atol=1e-12)
    torch.testing.assert_close(feat, ref_feat, rtol=0, atol=1e-12)
    assert 0.05 < (ref_occ > 0).double().mean() < 0.95


def test_cutoff_changes_the_result_like_the_reference():
    inputs = random_gaussians(1, 10, 3, seed=1)
    for cutoff in (1.5, 2.0):
        occ, feat = gaussian_splat(*inputs, GRID_MIN, VOXEL, SHAPE, cutoff=cutoff)
        ref_occ, ref_feat = dense_reference(*inputs, GRID_MIN, VOXEL, SHAPE, cutoff=cutoff)
        torch.testing.assert_close(occ, ref_occ, rtol=0, atol=1e-12)
        torch.testing.assert_close(feat, ref_feat, rtol=0, atol=1e-12)
    assert not torch.equal(gaussian_splat(*inputs, GRID_MIN, VOXEL, SHAPE, cutoff=1.5)[0], occ)


def test_gradients_match_dense_autograd():
    """All five gradients equal autograd through the dense reference, incl. a mean on a voxel centre."""
    inputs = random_gaussians(1, 8, 4, seed=2)
    # Gaussian 0 centred exactly on a voxel centre (g = 1 there: a zero factor in eq. (1)).
    inputs[0][0, 0] = torch.tensor(GRID_MIN, dtype=F64) + (
        torch.tensor([3.0, 2.0, 2.0]) + 0.5
    ) * torch.tensor(VOXEL, dtype=F64)
    inputs[0][0, 1] = inputs[0][0, 0] + 0.05  # overlapping it
    gen = torch.Generator().manual_seed(3)
    w_occ = torch.randn(1, *SHAPE, generator=gen, dtype=F64)
    w_feat = torch.randn(1, 4, *SHAPE, generator=gen, dtype=F64)

    def grads(fn):
        leaves = [t.clone().requires_grad_() for t in inputs]
        occ, feat = fn(*leaves, GRID_MIN, VOXEL, SHAPE)
        return torch.autograd.grad((occ * w_occ).sum() + (feat * w_feat).sum(), leaves)

    for name, ours, ref in zip(
        ('means', 'scales', 'rotations', 'opacities', 'features'),
        grads(gaussian_splat),
        grads(dense_reference),
    ):
        torch.testing.assert_close(ours, ref, rtol=1e-9, atol=1e-10, msg=f'gradient of {name}')
        assert ref.abs().max() > 1e-3, name  # the gradient is not trivially zero


def test_gradcheck_all_inputs():
    inputs = [t.requires_grad_() for t in random_gaussians(1, 4, 2, seed=4, spill=0.1)]
    shape = (4, 4, 3)
    assert torch.autograd.gradcheck(
        lambda *a: gaussian_splat(*a, GRID_MIN, VOXEL, shape), inputs, eps=1e-6, atol=1e-5, rtol=1e-4
    )


def test_float32_matches_reference_and_backpropagates():
    inputs64 = random_gaussians(1, 10, 3, seed=5)
    inputs32 = [t.float().requires_grad_() for t in inputs64]
    occ, feat = gaussian_splat(*inputs32, GRID_MIN, VOXEL, SHAPE)
    ref_occ, ref_feat = dense_reference(*inputs64, GRID_MIN, VOXEL, SHAPE)
    assert occ.dtype == torch.float32 and feat.dtype == torch.float32
    torch.testing.assert_close(occ.double(), ref_occ, rtol=0, atol=1e-5)
    torch.testing.assert_close(feat.double(), ref_feat, rtol=0, atol=1e-4)
    (occ.sum() + feat.square().sum()).backward()
    for t in inputs32:
        assert t.grad is not None and t.grad.dtype == torch.float32 and torch.isfinite(t.grad).all()


def test_bf16_autocast_keeps_geometry_in_float32():
    inputs = random_gaussians(1, 6, 3, seed=6, dtype=torch.float32)
    bf16 = [t.bfloat16() for t in inputs]
    with torch.autocast('cpu', dtype=torch.bfloat16):
        occ, feat = gaussian_splat(*bf16, GRID_MIN, VOXEL, SHAPE)
    ref_occ, ref_feat = gaussian_splat(*[t.float() for t in bf16], GRID_MIN, VOXEL, SHAPE)
    assert occ.dtype == torch.float32 and feat.dtype == torch.float32
    torch.testing.assert_close(occ, ref_occ, rtol=0, atol=1e-6)
    torch.testing.assert_close(feat, ref_feat, rtol=0, atol=1e-6)


def test_many_chunks_equal_one_chunk(monkeypatch):
    # lags.ops re-exports the function under the module's name, hence import_module.
    module = importlib.import_module('lags.ops.gaussian_splat')

    inputs = random_gaussians(2, 12, 3, seed=7)
    gen = torch.Generator().manual_seed(8)
    w_feat = torch.randn(2, 3, *SHAPE, generator=gen, dtype=F64)

    def run():
        leaves = [t.clone().requires_grad_() for t in inputs]
        occ, feat = gaussian_splat(*leaves, GRID_MIN, VOXEL, SHAPE)
        return (occ, feat, *torch.autograd.grad(occ.sum() + (feat * w_feat).sum(), leaves))

    one = run()
    monkeypatch.setattr(module, 'CHUNK_ELEMENTS', 64 * 20)  # ~20 candidate pairs per chunk
    monkeypatch.setattr(module, 'MIN_CHANNELS_PER_PAIR', 64)
    many = run()
    for a, b in zip(one, many):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-13)


def test_zero_gaussians():
    inputs = [t[:, :0].requires_grad_() for t in random_gaussians(2, 3, 4, seed=9)]
    occ, feat = gaussian_splat(*inputs, GRID_MIN, VOXEL, SHAPE)
    assert occ.shape == (2, *SHAPE) and feat.shape == (2, 4, *SHAPE)
    assert occ.abs().sum() == 0 and feat.abs().sum() == 0
    (occ.sum() + feat.sum()).backward()
    assert inputs[4].grad.shape == (2, 0, 4)


def test_zero_opacity_gaussians_are_dropped():
    """The release removes opacity-0 Gaussians before the splat: no weight and no occupancy."""
    inputs = random_gaussians(1, 6, 3, seed=10)
    inputs[3] = torch.zeros_like(inputs[3])
    leaves = [t.clone().requires_grad_() for t in inputs]
    occ, feat = gaussian_splat(*leaves, GRID_MIN, VOXEL, SHAPE)
    assert occ.abs().max() == 0 and feat.abs().max() == 0
    (occ.sum() + feat.sum()).backward()
    assert all(torch.isfinite(t.grad).all() for t in leaves)
    # opacity_threshold below 0 keeps them: occupancy per eq. (1) (no opacity in it), weight 0 -> feat 0.
    occ, feat = gaussian_splat(*inputs, GRID_MIN, VOXEL, SHAPE, opacity_threshold=-1.0)
    ref_occ, _ = dense_reference(*inputs, GRID_MIN, VOXEL, SHAPE, opacity_threshold=-1.0)
    torch.testing.assert_close(occ, ref_occ, rtol=0, atol=1e-12)
    assert ref_occ.max() > 0.5 and feat.abs().max() == 0
    # Only the opacity-0 Gaussian of a mixed set is dropped (the threshold is strict: > 0 kept).
    inputs = random_gaussians(1, 6, 3, seed=10)
    inputs[3][0, 2] = 0.0
    kept = [t[:, [0, 1, 3, 4, 5]] for t in inputs]
    for a, b in zip(
        gaussian_splat(*inputs, GRID_MIN, VOXEL, SHAPE), gaussian_splat(*kept, GRID_MIN, VOXEL, SHAPE)
    ):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-14)


def test_features_are_zero_where_the_weight_sum_is_below_eps():
    """A voxel reached only by a low-opacity Gaussian: occupancy ~1, features 0 (release eps 1e-8)."""
    mean = torch.tensor(GRID_MIN, dtype=F64) + (torch.tensor([3, 2, 2]) + 0.5) * torch.tensor(
        VOXEL, dtype=F64
    )
    scales = torch.tensor([0.25, 0.2, 0.3], dtype=F64)
    # weight at the centre voxel: alpha (2 pi)^-1.5 / (s_x s_y s_z) = alpha * 4.2: below 1e-8 for 2e-9
    inputs = [
        mean.view(1, 1, 3), scales.view(1, 1, 3), torch.tensor([[[1.0, 0.0, 0.0, 0.0]]], dtype=F64),
        torch.tensor([[2e-9]], dtype=F64), torch.tensor([[[1.5, -2.0]]], dtype=F64),
    ]  # fmt: skip
    occ, feat, stats = gaussian_splat(*inputs, GRID_MIN, VOXEL, SHAPE, return_stats=True)
    assert occ[0, 3, 2, 2] == pytest.approx(1.0) and feat.abs().max() == 0
    assert 0 < stats.weight_sum.max() <= 1e-8 and stats.features_ungated.abs().max() == 0
    occ0, feat0 = gaussian_splat(*inputs, GRID_MIN, VOXEL, SHAPE, weight_eps=0.0)
    torch.testing.assert_close(occ0, occ, rtol=0, atol=0)
    expected = torch.where(occ > 0, occ, 0.0).unsqueeze(1) * inputs[4].view(1, 2, 1, 1, 1)
    torch.testing.assert_close(feat0, expected, rtol=1e-12, atol=0)
    # Gradients are zero through the gated-off average (and finite).
    leaves = [t.clone().requires_grad_() for t in inputs]
    gaussian_splat(*leaves, GRID_MIN, VOXEL, SHAPE)[1].sum().backward()
    assert leaves[4].grad.abs().max() == 0 and leaves[3].grad.abs().max() == 0


def test_every_cube_voxel_counts_beyond_three_sigma():
    """The release's neighbourhood: every voxel of the cube [c - r, c + r]^3 gets the Gaussian's
    full contribution, also the tail voxels beyond 3 sigma (the former q <= 9 cutoff dropped them);
    voxels outside the cube get nothing."""
    centre_idx = torch.tensor([3, 2, 2])
    shape = (10, 8, 7)  # larger than the cube (7 voxels a side)
    mean = torch.tensor(GRID_MIN, dtype=F64) + (centre_idx + 0.5) * torch.tensor(VOXEL, dtype=F64)
    scales = torch.tensor([0.25, 0.2, 0.3], dtype=F64)  # r = ceil(max(0.75/0.3, 0.6/0.25, 0.9/0.35)) = 3
    inputs = [
        mean.view(1, 1, 3),
        scales.view(1, 1, 3),
        torch.tensor([[[2.0, 0.0, 0.0, 0.0]]], dtype=F64),  # identity, unnormalised
        torch.tensor([[0.7]], dtype=F64),
        torch.tensor([[[1.5, -2.0]]], dtype=F64),
    ]
    occ, feat, stats = gaussian_splat(*inputs, GRID_MIN, VOXEL, shape, return_stats=True)
    assert stats.radius.tolist() == [[3]] and stats.centre.tolist() == [[[3, 2, 2]]]
    idx = torch.stack(torch.meshgrid(*[torch.arange(n) for n in shape], indexing='ij'), -1)
    d = (idx - centre_idx).to(F64) * torch.tensor(VOXEL, dtype=F64) / scales
    maha = d.square().sum(-1)
    in_cube = ((idx - centre_idx).abs() <= 3).all(-1)
    tail = in_cube & (maha > 9.0)
    assert tail.sum() > 10 and (~in_cube).any()
    expected_occ = torch.exp(-0.5 * maha) * in_cube
    torch.testing.assert_close(occ[0], expected_occ, rtol=0, atol=1e-14)
    assert (occ[0][tail] > 0).all()  # beyond 3 sigma, inside the cube: counted
    # One Gaussian: the weighted average is its own feature (where its weight > 1e-8), times occ.
    weight = 0.7 * (2 * math.pi) ** -1.5 / scales.prod() * expected_occ
    gated = torch.where(weight > 1e-8, expected_occ, 0.0)
    torch.testing.assert_close(feat[0], gated * torch.tensor([1.5, -2.0], dtype=F64).view(2, 1, 1, 1))
    torch.testing.assert_close(stats.weight_sum[0], weight, rtol=1e-12, atol=0)
    torch.testing.assert_close(stats.density[0], expected_occ, rtol=1e-12, atol=0)
    assert occ[0][~in_cube].abs().max() == 0 and feat[0][:, ~in_cube].abs().max() == 0
    # The former behaviour, a q <= 9 cutoff, survives as an option: it drops exactly the tail.
    occ3, _ = gaussian_splat(*inputs, GRID_MIN, VOXEL, shape, cutoff=3.0)
    torch.testing.assert_close(occ3[0], expected_occ * (maha <= 9.0), rtol=0, atol=1e-14)


def test_tight_footprint_is_the_ellipsoid_bounding_box():
    # Axis-aligned: half-extent 3 s / voxel = (2.4, 2.4, 2.57) voxels around a voxel centre
    # -> +-2 voxels per axis.
    grid_min = torch.zeros(3, dtype=F64)
    voxel = torch.full((3,), 0.5, dtype=F64)
    mean = torch.tensor([[5.25, 5.25, 5.25]], dtype=F64)  # centre of voxel (10, 10, 10)
    lo, size = tight_footprint(
        mean, torch.tensor([[0.4**2, 0.4**2, 0.43**2]], dtype=F64), grid_min, voxel, (40,) * 3, 3.0
    )
    assert lo.tolist() == [[8, 8, 8]] and size.tolist() == [[5, 5, 5]]
    # A needle rotated 45 degrees about z: x/y extents grow to 3 * sqrt((a^2 + b^2) / 2), z keeps
    # 3 * c; far smaller than the cube of its largest scale (+-ceil(3 * 2 / 0.5) = 12 on every axis).
    a, b, c = 2.0, 0.1, 0.1
    cov_diag = torch.tensor([[(a**2 + b**2) / 2, (a**2 + b**2) / 2, c**2]], dtype=F64)
    lo, size = tight_footprint(mean, cov_diag, grid_min, voxel, (40,) * 3, 3.0)
    half_xy = math.floor(3 * math.sqrt((a**2 + b**2) / 2) / 0.5)
    assert size.tolist() == [[2 * half_xy + 1, 2 * half_xy + 1, 1]]
    # Clipped at the grid border, empty when wholly outside.
    lo, size = tight_footprint(
        torch.tensor([[0.1, 5.25, -9.0]], dtype=F64), cov_diag, grid_min, voxel, (40,) * 3, 3.0
    )
    assert lo[0, 0] == 0 and size[0, 2] == 0


def test_gaussian_precision_inverts_the_covariance():
    gen = torch.Generator().manual_seed(14)
    scales = 0.1 + torch.rand(5, 3, generator=gen, dtype=F64)
    quat = torch.randn(5, 4, generator=gen, dtype=F64)
    rot = rotation_by_conjugation(quat)
    cov = rot @ torch.diag_embed(scales.square()) @ rot.transpose(1, 2)
    precision, cov_diag = gaussian_precision(scales, quat)
    torch.testing.assert_close(precision @ cov, torch.eye(3, dtype=F64).expand(5, 3, 3))
    torch.testing.assert_close(cov_diag, torch.diagonal(cov, dim1=-2, dim2=-1))


def test_cube_footprint_is_the_release_cube():
    grid_min = torch.zeros(3, dtype=F64)
    voxel = torch.full((3,), 0.5, dtype=F64)
    mean = torch.tensor([[5.25, 5.25, 5.25]], dtype=F64)  # centre of voxel (10, 10, 10)
    grid = (40,) * 3
    # radius ceil(3 * 0.4 / 0.5) = 3 voxels on every axis, whatever the other scales.
    lo, size, centre, radius = cube_footprint(
        mean, torch.tensor([[0.4, 0.1, 0.05]], dtype=F64), grid_min, voxel, grid
    )
    assert lo.tolist() == [[7, 7, 7]] and size.tolist() == [[7, 7, 7]]
    assert centre.tolist() == [[10, 10, 10]] and radius.tolist() == [3]
    # min_radius 1 for a tiny Gaussian; scale_multiplier and min_radius are options.
    tiny = torch.tensor([[0.01, 0.01, 0.01]], dtype=F64)
    assert cube_footprint(mean, tiny, grid_min, voxel, grid)[3].tolist() == [1]
    assert cube_footprint(mean, tiny, grid_min, voxel, grid, min_radius=2)[3].tolist() == [2]
    assert cube_footprint(mean, tiny * 40, grid_min, voxel, grid, scale_multiplier=1.0)[3].tolist() == [1]
    # Outside the grid: the centre is truncated, then clamped to the boundary voxel (not dropped);
    # the cube is clipped at the border.
    lo, size, centre, _ = cube_footprint(
        torch.tensor([[0.3, 5.25, -9.0], [-0.4, 25.0, 19.9]], dtype=F64),
        torch.full((2, 3), 0.4, dtype=F64), grid_min, voxel, grid,
    )  # fmt: skip
    assert centre.tolist() == [[0, 10, 0], [0, 39, 39]]
    assert lo.tolist() == [[0, 7, 0], [0, 36, 36]] and size.tolist() == [[4, 7, 4], [4, 4, 4]]


def test_cube_radius_is_computed_in_float32():
    """A 0.4 m scale at 0.4 m voxels: 0.4 * 3 / 0.4 is 3 in float32 (radius 3), 3.0000000447 in
    float64 on the same float32 values (radius 4); the release computes in float32, so do we."""
    voxel32 = torch.full((3,), 0.4, dtype=torch.float32)
    for dtype in (torch.float32, F64):
        scales = torch.full((1, 3), 0.4, dtype=torch.float32).to(dtype)
        found = cube_footprint(torch.zeros(1, 3, dtype=dtype), scales, -4 * voxel32, voxel32, (20,) * 3)
        assert found[3].tolist() == [3], dtype
    s64 = float(torch.tensor(0.4, dtype=torch.float32))
    assert math.ceil(s64 * 3.0 / 0.4) == 4  # float64 arithmetic would give 4


@pytest.mark.parametrize(
    'change, match',
    [
        (lambda a: a.__setitem__(1, -a[1]), 'scales'),
        (lambda a: a.__setitem__(2, torch.zeros_like(a[2])), 'rotations'),
        (lambda a: a.__setitem__(3, -a[3]), 'opacities'),
        (lambda a: a.__setitem__(0, a[0][..., :2]), r'means must have shape'),
        (lambda a: a.__setitem__(4, a[4][:, :2]), r'features must have shape \(B, G, C\)'),
        (lambda a: a[0].__setitem__((0, 0, 0), float('nan')), 'means contain NaN'),
    ],
)
def test_bad_inputs_raise(change, match):
    inputs = random_gaussians(1, 3, 2, seed=11)
    change(inputs)
    with pytest.raises((ValueError, TypeError), match=match):
        gaussian_splat(*inputs, GRID_MIN, VOXEL, SHAPE)


def test_bad_grid_raises():
    inputs = random_gaussians(1, 3, 2, seed=12)
    with pytest.raises(ValueError, match='grid_shape'):
        gaussian_splat(*inputs, GRID_MIN, VOXEL, (4, 4))
    with pytest.raises(ValueError, match='voxel_size'):
        gaussian_splat(*inputs, GRID_MIN, (0.3, 0.0, 0.3), SHAPE)
    with pytest.raises(ValueError, match='cutoff'):
        gaussian_splat(*inputs, GRID_MIN, VOXEL, SHAPE, cutoff=0.0)
    bad_options = dict(scale_multiplier=0.0, min_radius=1.5, weight_eps=-1e-8, opacity_threshold=float('nan'))
    for name, bad in bad_options.items():
        with pytest.raises(ValueError, match=name):
            gaussian_splat(*inputs, GRID_MIN, VOXEL, SHAPE, **{name: bad})


# ---------------------------------------------------------------- value checks (issue 17, item 4)
@pytest.mark.parametrize('bad', [float('nan'), float('inf'), -float('inf')])
def test_non_finite_features_raise_naming_dtype_and_index(bad):
    inputs = random_gaussians(1, 3, 2, seed=13, dtype=torch.float32)
    inputs[4][0, 2, 1] = bad
    with pytest.raises(
        ValueError, match=r'features \(torch.float32, shape \(1, 3, 2\)\) contain 1 NaN or inf'
    ) as e:
        gaussian_splat(*inputs, GRID_MIN, VOXEL, SHAPE)
    assert 'index (0, 2, 1)' in str(e.value)


@pytest.mark.parametrize(
    'bad, shown',
    [
        (1.5, r'\[0.\d+, 1.5\]'),
        (float('inf'), r'\[0.\d+, inf\]'),
        (float('nan'), r'\[nan, nan\]'),
        (-0.25, r'\[-0.25, '),
    ],
)
def test_opacities_outside_the_unit_interval_raise_naming_dtype_and_range(bad, shown):
    inputs = random_gaussians(1, 3, 2, seed=14)
    inputs[3][0, 1] = bad
    with pytest.raises(
        ValueError, match=r'opacities must be finite and in \[0, 1\], got torch.float64 values in ' + shown
    ):
        gaussian_splat(*inputs, GRID_MIN, VOXEL, SHAPE)


def test_opacity_bounds_are_accepted():
    inputs = random_gaussians(1, 3, 2, seed=15)
    inputs[3] = torch.tensor([[0.0, 1.0, 0.5]], dtype=F64)
    occ, _ = gaussian_splat(*inputs, GRID_MIN, VOXEL, SHAPE)
    assert occ.max() > 0


@pytest.mark.parametrize('dtype', [torch.float32, torch.float64, torch.bfloat16])
def test_scales_below_the_minimum_raise_naming_dtype_minimum_and_bound(dtype):
    compute = torch.float64 if dtype == torch.float64 else torch.float32
    bound = gs_module.MIN_SCALE[compute]
    inputs = random_gaussians(1, 3, 2, seed=16, dtype=dtype)
    inputs[1][0, 1, 2] = bound / 4
    with pytest.raises(ValueError, match=rf'scales .* >= {bound:g} m, .* compute dtype {compute}') as e:
        gaussian_splat(*inputs, GRID_MIN, VOXEL, SHAPE)
    assert f'got min {float(inputs[1].min()):.4g}' in str(e.value)
    assert (dtype == compute) != ('upcast' in str(e.value))


def test_min_scale_is_dtype_dependent():
    assert set(gs_module.MIN_SCALE) == {torch.float32, torch.float64}
    assert gs_module.MIN_SCALE[torch.float64] < gs_module.MIN_SCALE[torch.float32]
    # A float64 Gaussian far below the float32 bound is accepted.
    run_single_gaussian(gs_module.MIN_SCALE[torch.float32] / 1e6, torch.float64)


DYADIC_GRID_MIN, DYADIC_VOXEL = (-1.0, -0.5, 0.25), (0.25, 0.125, 0.5)


def run_single_gaussian(scale, dtype, opacity=1.0):
    """One isotropic Gaussian on a voxel centre (the worst case: alpha = 1, all scales equal).

    Returns occ and feat at that voxel and whether every input gradient is finite.
    """
    # A voxel centre exact in every dtype (dyadic grid): a micrometre Gaussian is about as narrow
    # as the float32 spacing of positions near 1 m (6e-8 m), so a centre rounded differently by an
    # engine would move it off its own voxel by a visible fraction of a sigma.
    centre = torch.tensor([3, 2, 2])
    mean = torch.tensor(DYADIC_GRID_MIN, dtype=F64) + (centre + 0.5) * torch.tensor(DYADIC_VOXEL, dtype=F64)
    inputs = [
        mean.view(1, 1, 3), torch.full((1, 1, 3), scale, dtype=F64),
        torch.tensor([[[0.9, 0.3, 0.2, 0.1]]], dtype=F64), torch.tensor([[opacity]], dtype=F64),
        torch.tensor([[[1.5, -2.0]]], dtype=F64),
    ]  # fmt: skip
    leaves = [t.to(dtype).requires_grad_() for t in inputs]
    occ, feat = gaussian_splat(*leaves, DYADIC_GRID_MIN, DYADIC_VOXEL, SHAPE)
    weight = torch.randn(feat.shape, generator=torch.Generator().manual_seed(17), dtype=F64).to(dtype)
    (3.0 * occ.sum() + (feat * weight).sum()).backward()
    finite = all(bool(torch.isfinite(t.grad).all()) for t in leaves)
    return occ[0, 3, 2, 2].item(), feat[0, :, 3, 2, 2].tolist(), finite


@pytest.mark.parametrize('dtype', [torch.float32, torch.float64])
def test_min_scale_is_the_measured_threshold(dtype, monkeypatch):
    # At the allowed minimum: finite gradients, and at the Gaussian's own centre g = 1, so
    # occ = 1 (eq. (1) has no opacity) and feat = occ * e (the only Gaussian there).
    bound = gs_module.MIN_SCALE[dtype]
    occ, feat, finite = run_single_gaussian(bound, dtype)
    assert finite
    assert occ == pytest.approx(1.0, abs=1e-6) and feat == pytest.approx([1.5, -2.0], rel=1e-6)
    # The finding behind the bound: without the check, the gradients turn non-finite just below
    # (c / finfo.max) ** (1/6), c = (2 pi)^-1.5 (2.39e-7 m in float32, 2.66e-52 m in float64):
    # c alpha / (s_x s_y s_z)**2 of the weight's backward overflows.
    limit = (gs_module.PDF_NORMALISER / torch.finfo(dtype).max) ** (1 / 6)
    assert limit < bound <= 10 * limit
    monkeypatch.setitem(gs_module.MIN_SCALE, dtype, 0.0)
    assert run_single_gaussian(limit * 1.02, dtype)[2]
    assert not run_single_gaussian(limit * 0.98, dtype)[2]
    # ... and far below, even the forward fails: 1 / s**2 overflows, so the occupancy at the
    # Gaussian's own centre is not 1 (NaN or 0, depending on the engine's order of inf * 0).
    far_below = run_single_gaussian(limit * 1e-14 if dtype == torch.float32 else 1e-160, dtype)[0]
    assert not far_below > 0.5


def test_model_configs_stay_above_the_checks():
    """No model config can produce scales below MIN_SCALE (the decoding head maps into scale_range)."""
    import glob
    import os.path as osp

    from mmengine.config import Config

    from lags.models.encoders.gaussian_decoding_head import GaussianDecodingHead

    def scale_ranges(node):
        if isinstance(node, dict):
            for key, value in node.items():
                if key == 'scale_range':
                    yield tuple(value)
                yield from scale_ranges(value)
        elif isinstance(node, list | tuple):
            for value in node:
                yield from scale_ranges(value)

    root = osp.join(osp.dirname(osp.dirname(osp.dirname(osp.abspath(__file__)))), 'configs', 'lags')
    found = []
    for path in sorted(glob.glob(osp.join(root, '*.py'))):
        found += list(scale_ranges(Config.fromfile(path).to_dict()))
    assert found, 'no scale_range in the configs'
    default = inspect.signature(GaussianDecodingHead.__init__).parameters['scale_range'].default
    smallest = min(r[0] for r in [*found, default])
    assert smallest >= 0.1 > 1e4 * gs_module.MIN_SCALE[torch.float32], found
