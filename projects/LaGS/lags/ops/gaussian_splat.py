"""Gaussian-to-voxel feature splatting: eqs. (1)-(2) of the LaGS paper (sec. III-C, stage 12).

The release's semantics (``vsplat3d`` / ``aggregate.cu`` and ``GaussianFeatureAggregator`` of
robot-learning-freiburg/LaGS), per batch element and voxel centre
``x = grid_min + (index + 0.5) * voxel_size``:

* neighbourhood: Gaussian ``i`` reaches the voxels of the axis-aligned cube ``[c_i - r_i, c_i + r_i]``
  of voxel indices, clipped to the grid, with the centre voxel
  ``c_i = clamp(trunc((mu_i - grid_min) / voxel_size), 0, n - 1)`` (a Gaussian outside the grid is
  moved to the boundary voxel for its cube, but evaluated at its true mean) and the radius
  ``r_i = max(min_radius, ceil(max_a(scale_multiplier * s_ia / voxel_size_a)))``; both computed in
  float32 whatever the compute dtype (as the release does; 0.4 m * 3 / 0.4 m is 3 there, 4 in
  float64). Every cube voxel counts, however many sigma away: there is no Mahalanobis cutoff
  unless ``cutoff`` asks for one (a speed option, off in the paper configs: it then also drops the
  cube voxels with ``q_i(x) > cutoff**2``, ``q_i(x) = (x - mu_i)^T Sigma_i^-1 (x - mu_i)``).
* Gaussians with ``alpha_i <= opacity_threshold`` (release: 0) are dropped before the splat: they
  give neither weight nor occupancy.
* ``g_i(x) = exp(-q_i(x) / 2)`` (the unnormalised Gaussian, the kernel's ``power``),
* occupancy, eq. (1): ``occ(x) = 1 - prod_i (1 - g_i(x))`` (opacity does not enter it),
* feature, eq. (2): ``feat(x) = occ(x) * sum_i w_i(x) e_i / sum_i w_i(x)`` where
  ``sum_i w_i(x) > weight_eps`` (release: 1e-8, the float32 kernel's epsilon, in every dtype), else 0,
  with ``w_i(x) = alpha_i * N(x | mu_i, Sigma_i) = alpha_i (2 pi)^(-3/2) / (s_x s_y s_z) g_i(x)``,
  the opacity-weighted normalised PDF (a small Gaussian weighs more per voxel than a wide one).
  A voxel reached only by low-opacity Gaussians has ``occ`` near 1 and ``feat = 0``.
* side outputs (``return_stats``): density ``sum_i g_i(x)``, the weight sum ``sum_i w_i(x)`` (the
  kernel's ``prob_sum``) and the ungated average ``sum_i w_i e_i / sum_i w_i``.

``Sigma_i = R_i diag(s_i)^2 R_i^T`` with ``R_i`` the rotation of the normalised quaternion
``(w, x, y, z)``. Contributions are summed per voxel; the gradient of the feature average is zero
where it is gated off (weight sum <= ``weight_eps``), and the integer structure (cubes, dropped
Gaussians) has no gradient.

Why it is written here: the release's op is CUDA-only; mmcv and mmdet3d have none. Cost and memory
follow the Gaussians' cubes (no Gaussians x voxels tensor, no pair x C tensor). Three engines compute
the same sums: the chunked pure-PyTorch path here (runs everywhere; a chunk's pairs as tensors, C-wide
work as CSR sparse products, an explicit backward that recomputes the pairs), the fused CPU kernel of
``csrc/gaussian_splat_cpu.cpp`` (default for CPU tensors, see cpu_kernels.py; it walks each cube's
(x, y) columns, and with a ``cutoff`` solves the z-interval inside the ellipsoid in closed form), and
the Triton kernels of ``lags/ops/triton`` (default for CUDA tensors), which walk voxel bricks against
the Gaussians whose cubes touch them. Geometry runs in float32 (float64 if any input is float64),
also under autocast; the integer structure is float32 always.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import ModuleType
from typing import NamedTuple

import torch
from torch import Tensor

from . import triton as triton_engine
from .cpu_kernels import load_splat_kernel, resolve_backend
from .serialize import MAX_DEPTH, serialize
from .splat_io import SplatInputs, voxel_volumes

#: Widening of every footprint box, in voxels, so that floating-point rounding never drops a voxel
#: centre that lies on the cutoff surface; extra pairs are removed by the exact cutoff test.
FOOTPRINT_PAD_VOXELS = 1e-4
#: Candidate pairs per chunk are chosen so that ``pairs * max(C, MIN_CHANNELS_PER_PAIR)`` stays
#: below this many elements: it bounds the transient memory of one chunk (~256 MiB in float32).
CHUNK_ELEMENTS = 1 << 26
MIN_CHANNELS_PER_PAIR = 64
#: Smallest standard deviation (metres) accepted, per compute dtype. Why: the backward of the
#: weight scale ``k = c alpha / (s_x s_y s_z)`` (``c = (2 pi)^(-3/2)``) forms
#: ``c alpha / (s_x s_y s_z)**2``, which overflows to inf (then 0 * inf = NaN) once
#: ``s_x s_y s_z < sqrt(c alpha / finfo.max)``. With all three scales equal and alpha = 1 (its
#: maximum) that is ``s < (c / finfo.max) ** (1/6)``: 2.39e-7 m in float32, 2.66e-52 m in float64,
#: exactly where the gradients turn non-finite when measured (bisection over isotropic, rotated and
#: overlapping Gaussians; tests/ops/test_gaussian_splat.py keeps the finding). The
#: forward's own limit (``1 / s**2`` overflowing the precision, zero occupancy at the Gaussian's
#: centre) lies lower, at 5.4e-20 m in float32. Each bound is that measured limit rounded up to the
#: next power of ten; the paper's configs never go below 0.1 m (GaussianDecodingHead scale_range).
MIN_SCALE: dict[torch.dtype, float] = {torch.float32: 1e-6, torch.float64: 1e-51}
#: Opacities are the alpha of eq. (2): a probability-like weight (the decoding head's sigmoid).
OPACITY_RANGE = (0.0, 1.0)
#: (2 pi)^(-3/2), the constant of the normalised 3D Gaussian PDF in the weight of eq. (2); it no
#: longer cancels in the ratio because the weight sum is compared with ``weight_eps``.
PDF_NORMALISER = (2.0 * math.pi) ** -1.5
#: The release's values of the op's options (``GaussianSplatter`` and the configs set them):
#: cube radius = max(RELEASE_MIN_RADIUS, ceil(RELEASE_SCALE_MULTIPLIER * s_max / voxel)), features
#: gated off where the weight sum is <= RELEASE_WEIGHT_EPS (the float32 kernel's epsilon),
#: Gaussians with opacity <= RELEASE_OPACITY_THRESHOLD dropped.
RELEASE_SCALE_MULTIPLIER = 3.0
RELEASE_MIN_RADIUS = 1
RELEASE_WEIGHT_EPS = 1e-8
RELEASE_OPACITY_THRESHOLD = 0.0


def _sparse_csr(crow: Tensor, col: Tensor, values: Tensor, size: tuple[int, int]) -> Tensor:
    with warnings.catch_warnings():
        # torch warns on every CSR construction that the layout is "in beta"; it is used as designed.
        warnings.filterwarnings('ignore', message='Sparse CSR tensor support is in beta')
        return torch.sparse_csr_tensor(crow, col, values, size, check_invariants=False)


def _crow_from_counts(counts: Tensor) -> Tensor:
    crow = counts.new_zeros(counts.numel() + 1)
    torch.cumsum(counts, 0, out=crow[1:])
    return crow


@dataclass
class SplatPlan:
    """Integer bookkeeping of one splat call (no gradients): which pairs to enumerate.

    ``order`` lists the Gaussians (flat index ``b * G + i``) with a non-empty footprint, sorted
    along a z-order curve of their centre cell so that one chunk touches a compact set of voxels;
    ``lo`` / ``size`` are their footprint boxes (first voxel index and voxels per axis), ``batch``
    their batch index, ``chunks`` (start, end) slices of ``order``.
    """

    order: Tensor  # (M,) int64
    lo: Tensor  # (M, 3) int64
    size: Tensor  # (M, 3) int64
    counts: Tensor  # (M,) int64, voxels in each box
    batch: Tensor  # (M,) int64
    chunks: list[tuple[int, int]]  # empty when ``kernel`` runs the plan
    batch_size: int
    grid_shape: tuple[int, int, int]
    grid_min: Tensor  # (3,) compute dtype
    voxel_size: Tensor  # (3,) compute dtype
    cutoff: float | None  # None: every voxel of each box counts (the release's cube)
    box_scan: bool = False  # test every voxel of each box (enumerate_box_pairs), not column intervals
    kernel: ModuleType | None = None  # the fused CPU kernel (cpu_kernels.py), or None: PyTorch chunks

    @property
    def cutoff_sq(self) -> float:
        """``cutoff**2``, inf without a cutoff (every q passes ``q <= cutoff_sq``)."""
        return math.inf if self.cutoff is None else float(self.cutoff) ** 2

    @property
    def scans_boxes(self) -> bool:
        """Whether every voxel of each box is visited (no cutoff: nothing to solve per column)."""
        return self.box_scan or self.cutoff is None

    @property
    def pair_enumerator(self) -> Callable:
        """(plan, start, stop, means, precision) -> the chunk's pairs, see :func:`enumerate_pairs`."""
        return enumerate_box_pairs if self.scans_boxes else enumerate_pairs

    @property
    def num_voxels(self) -> int:
        return self.grid_shape[0] * self.grid_shape[1] * self.grid_shape[2]


def build_plan(inputs: SplatInputs, box_scan: bool = False, kernel: ModuleType | None = None) -> SplatPlan:
    """Sorts and chunks the Gaussians of non-empty footprints.

    Args:
        inputs: the splat's inputs (see :class:`SplatInputs`); the means only set the spatial sort,
            the channels C the chunk size.
        box_scan: see :func:`splat_with_footprints`.
        kernel: the fused CPU kernel to run the plan with (None: the chunked PyTorch path).
    """
    means, lo, size = inputs.means, inputs.lo, inputs.size
    grid_min, voxel_size, grid_shape = inputs.grid_min, inputs.voxel_size, inputs.grid_shape
    cutoff = None if inputs.cutoff is None else float(inputs.cutoff)
    bsz, num, _ = means.shape
    channels = inputs.features.shape[-1]
    device = means.device
    shape_t = torch.tensor(grid_shape, device=device)
    counts = size.prod(-1).reshape(-1)
    keep = torch.nonzero(counts > 0).squeeze(1)
    depth = min(MAX_DEPTH, max(1, math.ceil(math.log2(max(grid_shape)))))
    cell = torch.floor((means.detach().reshape(-1, 3)[keep] - grid_min) / voxel_size)
    cell = torch.minimum(cell.clamp(min=0), (shape_t - 1).to(cell.dtype)).long()
    # Sort along a z-order curve of the centre cells, then (stably) by batch element.
    order = keep[torch.argsort(serialize(cell, depth=depth, order='z'))]
    order = order[torch.argsort(order // max(num, 1), stable=True)]
    counts_o = counts[order]
    chunks = [] if kernel is not None else _chunks(counts_o, channels)  # the fused kernel needs none
    return SplatPlan(
        order=order,
        lo=lo.reshape(-1, 3)[order],
        size=size.reshape(-1, 3)[order],
        counts=counts_o,
        batch=order // max(num, 1),
        chunks=chunks,
        batch_size=bsz,
        grid_shape=grid_shape,
        grid_min=grid_min,
        voxel_size=voxel_size,
        cutoff=cutoff,
        box_scan=box_scan,
        kernel=kernel,
    )


def _chunks(counts: Tensor, channels: int) -> list[tuple[int, int]]:
    """(start, stop) slices of Gaussians with ``counts`` candidate voxels each, within the chunk budget."""
    budget = max(1, CHUNK_ELEMENTS // max(channels, MIN_CHANNELS_PER_PAIR))
    ends = torch.cumsum(counts, 0).cpu()
    chunks = []
    start = 0
    while start < counts.numel():
        # Greedy: as many Gaussians as fit the budget; a Gaussian larger than it gets its own chunk.
        before = int(ends[start - 1]) if start > 0 else 0
        stop = int(torch.searchsorted(ends, torch.tensor(before + budget), right=True))
        stop = max(stop, start + 1)
        chunks.append((start, stop))
        start = stop
    return chunks


def _row_split(counts: Tensor) -> tuple[Tensor, Tensor]:
    """For items with ``counts[j]`` sub-items each: owner index and rank of every sub-item."""
    total = int(counts.sum())
    owner = torch.repeat_interleave(
        torch.arange(counts.numel(), device=counts.device), counts, output_size=total
    )
    rank = torch.arange(total, device=counts.device) - (torch.cumsum(counts, 0) - counts)[owner]
    return owner, rank


def enumerate_pairs(plan: SplatPlan, start: int, stop: int, means: Tensor, precision: Tensor):
    """The (Gaussian, voxel) pairs of one chunk with ``q <= cutoff**2``, by exact z-intervals.

    Needs a cutoff. The footprint's (x, y) columns are enumerated; along each column ``q`` is a
    quadratic in ``dz``, so the voxels inside the ellipsoid form one interval, solved in closed form
    and clipped to the box's z-range. Only the voxels of that interval become pairs (each then passes
    the exact ``q <= cutoff**2`` test), so the work per Gaussian is its columns plus its ellipsoid's
    voxels, not its whole box.

    Returns:
        local (P,) chunk-local Gaussian index, flat (P,) voxel index ``b * X*Y*Z + (x*Y + y)*Z + z``,
        offset (P, 3) ``x_voxel - mu`` in metres, q (P,); grouped by Gaussian and, within one,
        by increasing voxel index.
    """
    nx, ny, nz = plan.grid_shape
    gidx = plan.order[start:stop]
    lo, size = plan.lo[start:stop], plan.size[start:stop]
    mu = means.index_select(0, gidx)
    prec = precision.index_select(0, gidx).flatten(1)[:, [0, 1, 2, 4, 5, 8]]  # xx xy xz yy yz zz
    col_g, col_rank = _row_split(size[:, 0] * size[:, 1])
    g_size, g_lo, g_mu, p = (t.index_select(0, col_g) for t in (size, lo, mu, prec))
    ix = torch.div(col_rank, g_size[:, 1], rounding_mode='floor')
    iy = col_rank - ix * g_size[:, 1]
    x_idx, y_idx = g_lo[:, 0] + ix, g_lo[:, 1] + iy
    gmin, vs = plan.grid_min, plan.voxel_size
    dx = gmin[0] + (x_idx.to(mu.dtype) + 0.5) * vs[0] - g_mu[:, 0]
    dy = gmin[1] + (y_idx.to(mu.dtype) + 0.5) * vs[1] - g_mu[:, 1]
    # q(dz) = Pzz dz^2 + 2 lin dz + const along the column.
    p_zz = p[:, 5]
    lin = p[:, 2] * dx + p[:, 4] * dy
    const = p[:, 0] * dx * dx + 2 * p[:, 1] * dx * dy + p[:, 3] * dy * dy
    disc = lin * lin - p_zz * (const - plan.cutoff_sq)
    root = torch.sqrt(disc.clamp(min=0))
    z_lo = g_mu[:, 2] + (-lin - root) / p_zz  # metres
    z_hi = g_mu[:, 2] + (-lin + root) / p_zz
    z_first = g_lo[:, 2].to(mu.dtype)
    z_last = z_first + g_size[:, 2].to(mu.dtype) - 1
    first = torch.maximum(torch.ceil((z_lo - gmin[2]) / vs[2] - 0.5 - FOOTPRINT_PAD_VOXELS), z_first)
    first = first.clamp(max=nz)
    last = torch.minimum(torch.floor((z_hi - gmin[2]) / vs[2] - 0.5 + FOOTPRINT_PAD_VOXELS), z_last)
    length = torch.where(disc >= 0, (last - first + 1).clamp(min=0), torch.zeros_like(first)).long()
    dz_first = gmin[2] + (first + 0.5) * vs[2] - g_mu[:, 2]
    first_flat = (
        (plan.batch[start:stop].index_select(0, col_g) * nx + x_idx) * ny + y_idx
    ) * nz + first.long()
    # One packed gather per pair for the column quantities (float and integer).
    col, rank = _row_split(length)
    per_float = torch.stack((p_zz, lin, const, dz_first, dx, dy), 1).index_select(0, col)
    per_int = torch.stack((first_flat, col_g), 1).index_select(0, col)
    dz = per_float[:, 3] + rank.to(mu.dtype) * vs[2]
    q = (per_float[:, 0] * dz + 2 * per_float[:, 1]) * dz + per_float[:, 2]
    offset = torch.stack((per_float[:, 4], per_float[:, 5], dz), 1)
    local, flat = per_int[:, 1], per_int[:, 0] + rank
    inside = q <= plan.cutoff_sq
    if not bool(inside.all()):  # only rounding at the interval ends can fail the exact test
        keep = torch.nonzero(inside).squeeze(1)
        local, flat, offset, q = local[keep], flat[keep], offset[keep], q[keep]
    return local, flat, offset, q


def enumerate_box_pairs(plan: SplatPlan, start: int, stop: int, means: Tensor, precision: Tensor):
    """The pairs of one chunk: every voxel of each box, with ``q <= cutoff**2`` if there is a cutoff.

    Without a cutoff this is the release's cube (every voxel counts); with one, what a box-bounded op
    with a Mahalanobis test does (``box_scan``, measured by ``tools/benchmark_splat.py`` against
    :func:`enumerate_pairs`). Same return contract as :func:`enumerate_pairs`.
    """
    counts = plan.counts[start:stop]
    local, rank = _row_split(counts)
    size = plan.size[start:stop].index_select(0, local)
    ix = torch.div(rank, size[:, 1] * size[:, 2], rounding_mode='floor')
    rest = rank - ix * size[:, 1] * size[:, 2]
    iy = torch.div(rest, size[:, 2], rounding_mode='floor')
    index = torch.stack((ix, iy, rest - iy * size[:, 2]), 1) + plan.lo[start:stop].index_select(0, local)
    gidx = plan.order[start:stop].index_select(0, local)
    offset = plan.grid_min + (index.to(means.dtype) + 0.5) * plan.voxel_size - means.index_select(0, gidx)
    q = (offset * torch.einsum('pab,pb->pa', precision.index_select(0, gidx), offset)).sum(1)
    nx, ny, nz = plan.grid_shape
    batch = plan.batch[start:stop].index_select(0, local)
    flat = ((batch * nx + index[:, 0]) * ny + index[:, 1]) * nz + index[:, 2]
    if plan.cutoff is None:
        return local, flat, offset, q
    keep = torch.nonzero(q <= plan.cutoff_sq).squeeze(1)
    return local[keep], flat[keep], offset[keep], q[keep]


def _occupancy_factors(g: Tensor) -> tuple[Tensor, Tensor]:
    """log(1 - g) where g < 1 (else 0) and the indicator of exact zero factors (g == 1)."""
    is_zero = g >= 1.0
    log_factor = torch.log1p(-torch.where(is_zero, torch.zeros_like(g), g))
    return log_factor, is_zero.to(g.dtype)


def _kernel_plan_args(plan: SplatPlan) -> tuple:
    """The plan's integer bookkeeping and grid constants, in the fused kernel's argument order."""
    return (
        plan.order, plan.lo, plan.size, plan.batch, plan.batch_size, list(plan.grid_shape),
        plan.grid_min.tolist(), plan.voxel_size.tolist(), plan.cutoff_sq, FOOTPRINT_PAD_VOXELS,
        plan.scans_boxes,
    )  # fmt: skip


def _forward_sums_torch(means, precision, weight_scale, features, plan: SplatPlan):
    """Per-voxel sums of the forward, chunk by chunk: log_free, zero_factors, denom, density (V,),
    numer (V, C)."""
    total_voxels = plan.batch_size * plan.num_voxels
    log_free = means.new_zeros(total_voxels)  # sum of log(1 - g) over the factors g < 1
    zero_factors = means.new_zeros(total_voxels)  # number of factors with g == 1
    denom = means.new_zeros(total_voxels)  # sum_i w_i
    density = means.new_zeros(total_voxels)  # sum_i g_i
    numer = means.new_zeros(total_voxels, features.shape[1])  # sum_i w_i e_i, voxel-major
    for start, stop in plan.chunks:
        local, flat, _, q = plan.pair_enumerator(plan, start, stop, means, precision)
        if local.numel() == 0:
            continue
        g = torch.exp(-0.5 * q)
        log_factor, is_zero = _occupancy_factors(g)
        log_free.index_add_(0, flat, log_factor)
        zero_factors.index_add_(0, flat, is_zero)
        density.index_add_(0, flat, g)
        gidx = plan.order[start:stop]
        w = weight_scale.index_select(0, gidx).index_select(0, local) * g
        denom.index_add_(0, flat, w)
        # sum_i w_i e_i as a voxel-major CSR over the voxels this chunk touches.
        by_voxel = torch.argsort(flat, stable=True)
        voxels, per_voxel = torch.unique_consecutive(flat[by_voxel], return_counts=True)
        weights = _sparse_csr(
            _crow_from_counts(per_voxel), local[by_voxel], w[by_voxel], (voxels.numel(), stop - start)
        )
        numer.index_add_(0, voxels, weights @ features[gidx])
    return log_free, zero_factors, denom, density, numer


def gated_ratio(occ: Tensor, denom: Tensor, weight_eps: float) -> Tensor:
    """``occ / denom`` where ``denom > weight_eps``, else 0: d feat / d numer of eq. (2) (V,)."""
    valid = denom > weight_eps
    return torch.where(valid, occ / torch.where(valid, denom, torch.ones_like(denom)), 0.0)


class _GaussianSplatFunction(torch.autograd.Function):
    """Sparse splat with an explicit backward; inputs are flattened over (B, G).

    Returns occ (B, X, Y, Z), feat (B, C, X, Y, Z) and, without gradients, density and the weight
    sum (B, X, Y, Z).
    """

    @staticmethod
    def forward(ctx, means, precision, weight_scale, features, plan: SplatPlan, weight_eps: float):
        if plan.kernel is not None:
            log_free, zero_factors, denom, density, numer = plan.kernel.forward(
                means, precision, weight_scale, features, *_kernel_plan_args(plan)
            )
        else:
            log_free, zero_factors, denom, density, numer = _forward_sums_torch(
                means, precision, weight_scale, features, plan
            )
        occ = torch.where(zero_factors > 0, torch.ones_like(log_free), -torch.expm1(log_free))
        feat = numer.mul_(gated_ratio(occ, denom, weight_eps).unsqueeze(1))  # occ * numer / denom, in place
        occ, feat, density, weight_sum = voxel_volumes(
            ctx, plan.batch_size, plan.grid_shape, occ, feat, density, denom
        )
        ctx.plan = plan
        ctx.weight_eps = weight_eps
        ctx.save_for_backward(
            means, precision, weight_scale, features, log_free, zero_factors, denom, occ, feat
        )
        return occ, feat, density, weight_sum

    @staticmethod
    def backward(ctx, grad_occ, grad_feat, _grad_density, _grad_weight_sum):
        plan: SplatPlan = ctx.plan
        means, precision, weight_scale, features, log_free, zero_factors, denom, occ, feat = ctx.saved_tensors
        bsz, channels = plan.batch_size, features.shape[1]
        total_voxels = bsz * plan.num_voxels
        occ_flat = occ.reshape(-1)
        grad_occ = grad_occ.reshape(-1) if grad_occ is not None else torch.zeros_like(occ_flat)
        if grad_feat is None:
            grad_feat = torch.zeros_like(feat)
        # Voxel-major (V, C) views; a copy only if the incoming gradient is not channels-last.
        grad_feat = grad_feat.permute(0, 2, 3, 4, 1).reshape(total_voxels, channels)
        feat = feat.permute(0, 2, 3, 4, 1).reshape(total_voxels, channels)
        # <dL/dfeat, F> with F = numer / denom = feat / occ (occ > 0 wherever denom > 0).
        safe_occ = torch.where(occ_flat > 0, occ_flat, torch.ones_like(occ_flat))
        grad_dot_avg = torch.einsum('vc,vc->v', grad_feat, feat) / safe_occ
        # A = occ / denom; dL/dnumer = A * dL/dfeat, dL/ddenom = -A * <dL/dfeat, F>.
        ratio = gated_ratio(occ_flat, denom, ctx.weight_eps)
        voxel_terms = _VoxelGradients(
            grad_feat=grad_feat,
            ratio=ratio,
            grad_denom=-ratio * grad_dot_avg,
            grad_occ_total=grad_occ + grad_dot_avg,  # dL/docc through both outputs
            log_free=log_free,
            zero_factors=zero_factors,
            free_all=torch.exp(log_free),
        )
        if plan.kernel is not None:
            grads = _backward_kernel(means, precision, weight_scale, features, plan, voxel_terms)
        else:
            grads = _backward_torch(
                means, precision, weight_scale, features, plan, voxel_terms, ctx.needs_input_grad[:4]
            )
        return (*(g if need else None for g, need in zip(grads, ctx.needs_input_grad[:4])), None, None)


@dataclass
class _VoxelGradients:
    """Per-voxel quantities of the backward, shared by both paths (V = B * X * Y * Z)."""

    grad_feat: Tensor  # (V, C) dL/dfeat, voxel-major
    ratio: Tensor  # (V,) occ / denom (0 where denom <= weight_eps)
    grad_denom: Tensor  # (V,) dL/ddenom = -ratio * <dL/dfeat, numer / denom>
    grad_occ_total: Tensor  # (V,) dL/docc through both outputs
    log_free: Tensor  # (V,) sum of log(1 - g) over the factors g < 1
    zero_factors: Tensor  # (V,) number of factors g == 1
    free_all: Tensor  # (V,) exp(log_free)


def _backward_kernel(means, precision, weight_scale, features, plan: SplatPlan, t: _VoxelGradients):
    """dL/d(means, precision, weight_scale, features) with the fused CPU kernel."""
    grad_features, grad_scale, sums = plan.kernel.backward(
        means, precision, weight_scale, features, *_kernel_plan_args(plan),
        t.grad_feat.contiguous(), t.ratio, t.grad_denom, t.grad_occ_total,
        t.zero_factors, t.free_all,
    )  # fmt: skip
    grad_means = -2.0 * torch.einsum('gab,gb->ga', precision, sums[:, :3])
    return grad_means, sums[:, 3:].reshape(-1, 3, 3), grad_scale, grad_features


def _backward_torch(means, precision, weight_scale, features, plan: SplatPlan, t: _VoxelGradients, needs):
    """dL/d(means, precision, weight_scale, features), chunk by chunk (pairs recomputed, not stored)."""
    need_means, need_prec, need_scale, need_feat = needs
    total_voxels = plan.batch_size * plan.num_voxels
    grad_numer = t.grad_feat * t.ratio.unsqueeze(1)
    grad_denom, grad_occ_total, free_all = t.grad_denom, t.grad_occ_total, t.free_all
    log_free, zero_factors = t.log_free, t.zero_factors
    grad_means = torch.zeros_like(means) if need_means else None
    grad_prec = torch.zeros_like(precision) if need_prec else None
    grad_scale = torch.zeros_like(weight_scale) if need_scale else None
    grad_features = torch.zeros_like(features) if need_feat else None
    for start, stop in plan.chunks:
        local, flat, offset, q = plan.pair_enumerator(plan, start, stop, means, precision)
        if local.numel() == 0:
            continue
        n_local = stop - start
        gidx = plan.order[start:stop]
        g = torch.exp(-0.5 * q)
        k = weight_scale.index_select(0, gidx).index_select(0, local)
        w = k * g
        crow = _crow_from_counts(torch.bincount(local, minlength=n_local))
        if need_feat:
            # dL/de_i = sum_v w_iv dL/dnumer_v: Gaussian-major CSR times the voxel gradient.
            grad_features[gidx] = _sparse_csr(crow, flat, w, (n_local, total_voxels)) @ grad_numer
        if not (need_means or need_prec or need_scale):
            continue
        # dL/dw_iv = <dL/dnumer_v, e_i> + dL/ddenom_v (a sampled dense-dense product).
        pattern = _sparse_csr(crow, flat, torch.ones_like(w), (n_local, total_voxels))
        grad_w = torch.sparse.sampled_addmm(pattern, features[gidx], grad_numer.t(), beta=0.0).values()
        grad_w = grad_w + grad_denom[flat]
        if need_scale:
            grad_scale[gidx] = torch.zeros(n_local, dtype=g.dtype, device=g.device).index_add_(
                0, local, grad_w * g
            )
        if not (need_means or need_prec):
            continue
        # d occ / d g_i = prod_{j != i} (1 - g_j), with exact zero factors counted apart.
        log_factor, is_zero = _occupancy_factors(g)
        zeros_here = zero_factors[flat]
        others = torch.where(
            is_zero > 0,
            free_all[flat] * (zeros_here == 1),
            torch.exp(log_free[flat] - log_factor) * (zeros_here == 0),
        )
        grad_g = grad_occ_total[flat] * others + grad_w * k
        grad_q = -0.5 * g * grad_g
        # q = d^T P d with d = x - mu: dq/dmu = -2 P d, dq/dP = d d^T. Sum dq d and dq d d^T
        # per Gaussian first, then apply P once per Gaussian (no per-pair 3x3 gather).
        moments = torch.cat(
            (
                grad_q.unsqueeze(1) * offset,
                (grad_q.view(-1, 1, 1) * offset.unsqueeze(2) * offset.unsqueeze(1)).flatten(1),
            ),
            1,
        )
        sums = torch.zeros(n_local, 12, dtype=g.dtype, device=g.device).index_add_(0, local, moments)
        if need_means:
            grad_means[gidx] = -2.0 * torch.einsum('gab,gb->ga', precision[gidx], sums[:, :3])
        if need_prec:
            grad_prec[gidx] = sums[:, 3:].view(n_local, 3, 3)
    return grad_means, grad_prec, grad_scale, grad_features


def quaternion_to_rotation(quaternions: Tensor) -> Tensor:
    """(..., 4) quaternions (w, x, y, z), any non-zero norm -> (..., 3, 3) rotation matrices."""
    w, x, y, z = (quaternions / quaternions.norm(dim=-1, keepdim=True)).unbind(-1)
    rows = (
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    )  # fmt: skip
    return torch.stack(rows, -1).unflatten(-1, (3, 3))


def gaussian_precision(scales: Tensor, rotations: Tensor) -> tuple[Tensor, Tensor]:
    """``Sigma^-1 = R diag(s)^-2 R^T`` (..., 3, 3) in m^-2, and ``Sigma_aa`` (..., 3) in m^2 (detached).

    Args:
        scales: (..., 3) standard deviations in metres. rotations: (..., 4) quaternions (w, x, y, z).
    """
    rot = quaternion_to_rotation(rotations)
    precision = (rot / scales.square().unsqueeze(-2)) @ rot.transpose(-1, -2)
    with torch.no_grad():  # only footprints use it
        covariance_diag = (rot.square() * scales.square().unsqueeze(-2)).sum(-1)
    return precision, covariance_diag


def tight_footprint(
    means: Tensor,
    covariance_diag: Tensor,
    grid_min: Tensor,
    voxel_size: Tensor,
    grid_shape: Sequence[int],
    cutoff: float,
) -> tuple[Tensor, Tensor]:
    """Voxel boxes of the cutoff ellipsoids: first index and size per axis, clipped to the grid.

    Args:
        means: (..., 3) metres. covariance_diag: (..., 3) ``Sigma_aa`` in m^2.
        grid_min, voxel_size: (3,) metres. grid_shape: (X, Y, Z). cutoff: Mahalanobis radius.

    Returns:
        lo (..., 3) int64 and size (..., 3) int64 (0 on an axis where the box misses the grid): the
        voxels whose centres lie within ``cutoff * sqrt(Sigma_aa)`` of the mean on every axis.
    """
    half = cutoff * covariance_diag.sqrt()
    return _box_from_interval(means - half, means + half, grid_min, voxel_size, grid_shape)


def cube_footprint(
    means: Tensor,
    scales: Tensor,
    grid_min: Tensor,
    voxel_size: Tensor,
    grid_shape: Sequence[int],
    scale_multiplier: float = RELEASE_SCALE_MULTIPLIER,
    min_radius: int = RELEASE_MIN_RADIUS,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The release's neighbourhood: a cube of voxel indices around each Gaussian's centre voxel.

    Computed in float32 whatever the inputs' dtype, as the release does (its radius of a 0.4 m scale
    at 0.4 m voxels is 3; float64 arithmetic would give 4):
    centre ``c = clamp(trunc((mu - grid_min) / voxel_size), 0, n - 1)``, radius
    ``r = max(min_radius, ceil(max_a(s_a * scale_multiplier / voxel_size_a)))``, cube
    ``[clamp(c - r, 0, n), clamp(c + r + 1, 0, n))`` per axis.

    Args:
        means: (..., 3) metres. scales: (..., 3) standard deviations, metres.
        grid_min, voxel_size: (3,) metres. grid_shape: (X, Y, Z).
        scale_multiplier: sigmas covered by the radius (release: 3). min_radius: voxels (release: 1).

    Returns:
        lo (..., 3) int64 first voxel, size (..., 3) int64 voxels per axis, centre (..., 3) int64 and
        radius (...,) int64.
    """
    f32 = torch.float32
    gmin, vsize = grid_min.to(f32), voxel_size.to(f32)
    limit = torch.tensor(grid_shape, dtype=torch.int64, device=means.device)
    centre = torch.trunc((means.detach().to(f32) - gmin) / vsize).clamp(-(2**30), 2**30).long()
    centre = torch.minimum(centre.clamp(min=0), limit - 1)
    spread = (scales.detach().to(f32) * scale_multiplier) / vsize
    radius = torch.ceil(spread.amax(-1)).long().clamp(min=int(min_radius))
    first = torch.minimum((centre - radius.unsqueeze(-1)).clamp(min=0), limit)
    stop = torch.minimum((centre + radius.unsqueeze(-1) + 1).clamp(min=0), limit)
    return first, stop - first, centre, radius


def splat_footprints(
    means: Tensor,
    scales: Tensor,
    covariance_diag: Tensor,
    opacities: Tensor,
    grid_min: Tensor,
    voxel_size: Tensor,
    grid_shape: Sequence[int],
    cutoff: float | None = None,
    scale_multiplier: float = RELEASE_SCALE_MULTIPLIER,
    min_radius: int = RELEASE_MIN_RADIUS,
    opacity_threshold: float = RELEASE_OPACITY_THRESHOLD,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """The boxes :func:`gaussian_splat` splats over: the release's cubes, minus dropped Gaussians.

    With a ``cutoff`` each cube is intersected with the cutoff ellipsoid's bounding box
    (:func:`tight_footprint`): the same pairs (cube voxels within the cutoff), fewer columns.

    Args:
        means, scales, covariance_diag: (..., 3) metres / m^2. opacities: (...,).
        grid_min, voxel_size: (3,) metres. grid_shape: (X, Y, Z). Options: see :func:`gaussian_splat`.

    Returns:
        lo, size (..., 3) int64 boxes (size 0 for a dropped Gaussian), centre (..., 3) and radius
        (...,) int64 of the cubes, kept (...,) bool (opacity > opacity_threshold).
    """
    lo, size, centre, radius = cube_footprint(
        means, scales, grid_min, voxel_size, grid_shape, scale_multiplier, min_radius
    )
    if cutoff is not None:
        tight_lo, tight_size = tight_footprint(
            means, covariance_diag, grid_min, voxel_size, grid_shape, cutoff
        )
        stop = torch.minimum(lo + size, tight_lo + tight_size)
        lo = torch.maximum(lo, tight_lo)
        size = (stop - lo).clamp(min=0)
    kept = opacities.detach() > opacity_threshold
    return lo, size * kept.unsqueeze(-1), centre, radius, kept


def pdf_weight_scale(opacities: Tensor, scales: Tensor) -> Tensor:
    """``alpha (2 pi)^(-3/2) / (s_x s_y s_z)`` (...,) in m^-3: the weight of eq. (2) is this times g.

    The opacity times the normalised PDF's constant (``det(Sigma)^(1/2) = s_x s_y s_z``).
    """
    return opacities * PDF_NORMALISER / scales.prod(-1)


def _box_from_interval(lower, upper, grid_min, voxel_size, grid_shape):
    """Voxel-index box of the centres inside [lower, upper] (metres), clipped to the grid."""
    first = torch.ceil((lower - grid_min) / voxel_size - 0.5 - FOOTPRINT_PAD_VOXELS)
    last = torch.floor((upper - grid_min) / voxel_size - 0.5 + FOOTPRINT_PAD_VOXELS)
    return _clip_box(first, last, grid_shape)


def _clip_box(first: Tensor, last: Tensor, grid_shape: Sequence[int]) -> tuple[Tensor, Tensor]:
    """Float voxel indices [first, last] per axis -> int64 (lo, size) inside the grid (size 0: none)."""
    limit = torch.tensor(grid_shape, dtype=first.dtype, device=first.device)
    first = torch.minimum(first.clamp(min=0), limit)
    last = torch.maximum(torch.minimum(last, limit - 1), first - 1)
    return first.long(), (last - first + 1).long()


def _as_vector(value, name: str, device, dtype) -> Tensor:
    t = torch.as_tensor(value, dtype=dtype, device=device).reshape(-1)
    if t.numel() != 3 or not torch.isfinite(t).all():
        raise ValueError(f'gaussian_splat: {name} must be 3 finite numbers, got {value!r}')
    return t


def _compute_dtype(tensors: Sequence[Tensor]) -> torch.dtype:
    """float64 if any input is float64, else float32 (bf16 / fp16 inputs are upcast)."""
    return torch.float64 if any(t.dtype == torch.float64 for t in tensors) else torch.float32


def check_options(cutoff, scale_multiplier, min_radius, weight_eps, opacity_threshold) -> None:
    """Clear errors for bad option values (each named)."""
    if cutoff is not None and not (
        isinstance(cutoff, int | float)
        and not isinstance(cutoff, bool)
        and math.isfinite(cutoff)
        and cutoff > 0
    ):
        raise ValueError(f'gaussian_splat: cutoff must be None or a positive finite number, got {cutoff!r}')
    if not (
        isinstance(scale_multiplier, int | float) and math.isfinite(scale_multiplier) and scale_multiplier > 0
    ):
        raise ValueError(
            f'gaussian_splat: scale_multiplier must be a positive number, got {scale_multiplier!r}'
        )
    if isinstance(min_radius, bool) or not isinstance(min_radius, int) or min_radius < 0:
        raise ValueError(f'gaussian_splat: min_radius must be an int >= 0 (voxels), got {min_radius!r}')
    if not (isinstance(weight_eps, int | float) and math.isfinite(weight_eps) and weight_eps >= 0):
        raise ValueError(f'gaussian_splat: weight_eps must be a finite number >= 0, got {weight_eps!r}')
    if not (isinstance(opacity_threshold, int | float) and math.isfinite(opacity_threshold)):
        raise ValueError(
            f'gaussian_splat: opacity_threshold must be a finite number, got {opacity_threshold!r}'
        )


def _check_inputs(means, scales, rotations, opacities, features, grid_shape):
    named = (
        ('means', means, 3), ('scales', scales, 3), ('rotations', rotations, 4),
        ('opacities', opacities, None), ('features', features, -1),
    )  # fmt: skip
    for name, t, last in named:
        if not isinstance(t, Tensor) or not t.dtype.is_floating_point:
            what = t.dtype if isinstance(t, Tensor) else type(t).__name__
            raise TypeError(f'gaussian_splat: {name} must be a floating-point tensor, got {what}')
        want_dims = 2 if last is None else 3
        if (
            t.dim() != want_dims
            or t.shape[:2] != means.shape[:2]
            or (last not in (None, -1) and t.shape[2] != last)
        ):
            expect = {None: '(B, G)', -1: '(B, G, C)', 3: '(B, G, 3)', 4: '(B, G, 4)'}[last]
            raise ValueError(
                f'gaussian_splat: {name} must have shape {expect} matching means (B, G, 3) = '
                f'{tuple(means.shape)}, got {tuple(t.shape)}'
            )
        if t.device != means.device:
            raise ValueError(f'gaussian_splat: {name} is on {t.device}, means on {means.device}')
    if means.dim() != 3 or means.shape[2] != 3:
        raise ValueError(f'gaussian_splat: means must have shape (B, G, 3), got {tuple(means.shape)}')
    if len(grid_shape) != 3 or any(isinstance(n, bool) or int(n) != n or n < 1 for n in grid_shape):
        raise ValueError(f'gaussian_splat: grid_shape must be 3 positive ints (X, Y, Z), got {grid_shape!r}')
    if means.shape[1] == 0:
        return  # no Gaussians: no values to check
    dtype = _compute_dtype([t for _, t, _ in named])
    with torch.no_grad():
        # One reduction per input, read back in a single transfer. aminmax propagates NaN and shows
        # inf, so "min and max finite" means "all finite" (and is ~10x cheaper than isfinite().all()).
        norms = rotations.norm(dim=-1)
        stats = (
            *means.aminmax(), *scales.aminmax(), *norms.aminmax(), *opacities.aminmax(),
            *(features.aminmax() if features.numel() else (features.new_zeros(()),) * 2),
        )  # fmt: skip
        (m_min, m_max, s_min, s_max, n_min, n_max, o_min, o_max, f_min, f_max) = torch.stack(
            [v.to(dtype) for v in stats]
        ).tolist()
    if not (math.isfinite(m_min) and math.isfinite(m_max)):
        raise ValueError(
            f'gaussian_splat: means contain NaN or inf ({means.dtype}, shape {tuple(means.shape)})'
        )
    min_scale = MIN_SCALE[dtype]
    # compared in the compute dtype: a float32 tensor holding 1e-6 is 9.99999997e-7 in Python
    if not (math.isfinite(s_max) and s_min >= torch.tensor(min_scale, dtype=dtype).item()):  # NaN fails
        upcast = '' if scales.dtype == dtype else f' (scales are {scales.dtype}, upcast)'
        raise ValueError(
            f'gaussian_splat: scales must be finite standard deviations >= {min_scale:g} m, the smallest '
            f'that keeps the gradients finite in the compute dtype {dtype}{upcast}; got min {s_min:.4g}, '
            f'max {s_max:.4g}'
        )
    if not (math.isfinite(n_max) and n_min > 0):
        raise ValueError(
            'gaussian_splat: rotations must be finite quaternions (w, x, y, z) of non-zero norm, got '
            f'{rotations.dtype} norms in [{n_min:.4g}, {n_max:.4g}]'
        )
    lo, hi = OPACITY_RANGE
    if not (lo <= o_min and o_max <= hi):  # NaN fails, inf is out of range
        raise ValueError(
            f'gaussian_splat: opacities must be finite and in [{lo:g}, {hi:g}], got {opacities.dtype} '
            f'values in [{o_min:.4g}, {o_max:.4g}]'
        )
    if not (math.isfinite(f_min) and math.isfinite(f_max)):
        bad = torch.nonzero(~torch.isfinite(features))
        raise ValueError(
            f'gaussian_splat: features ({features.dtype}, shape {tuple(features.shape)}) contain '
            f'{bad.shape[0]} NaN or inf values, first at index {tuple(bad[0].tolist())}'
        )


class SplatStats(NamedTuple):
    """Side outputs of :func:`gaussian_splat` (``return_stats=True``), without gradients."""

    density: Tensor  # (B, X, Y, Z) sum_i g_i
    weight_sum: Tensor  # (B, X, Y, Z) sum_i w_i (the release's prob_sum)
    features_ungated: Tensor  # (B, C, X, Y, Z) sum_i w_i e_i / sum_i w_i (0 where gated off)
    centre: Tensor  # (B, G, 3) int64 centre voxel of each cube (x, y, z)
    radius: Tensor  # (B, G) int64 cube radius in voxels
    kept: Tensor  # (B, G) bool: opacity > opacity_threshold


def gaussian_splat(
    means: Tensor,
    scales: Tensor,
    rotations: Tensor,
    opacities: Tensor,
    features: Tensor,
    grid_min: Sequence[float] | Tensor,
    voxel_size: Sequence[float] | Tensor,
    grid_shape: Sequence[int],
    cutoff: float | None = None,
    *,
    scale_multiplier: float = RELEASE_SCALE_MULTIPLIER,
    min_radius: int = RELEASE_MIN_RADIUS,
    weight_eps: float = RELEASE_WEIGHT_EPS,
    opacity_threshold: float = RELEASE_OPACITY_THRESHOLD,
    backend: str | None = None,
    return_stats: bool = False,
) -> tuple[Tensor, Tensor] | tuple[Tensor, Tensor, SplatStats]:
    """Splats feature-bearing 3D Gaussians into a voxel grid (paper eqs. (1)-(2), see module doc).

    Args:
        means: (B, G, 3) centres mu in metres.
        scales: (B, G, 3) standard deviations along the Gaussian's own axes, metres, finite and
            >= ``MIN_SCALE[compute dtype]`` (1e-6 m in float32, 1e-51 m in float64; smaller ones
            overflow the gradients, see :data:`MIN_SCALE`).
        rotations: (B, G, 4) quaternions (w, x, y, z), normalised here (any non-zero norm).
        opacities: (B, G) alpha in [0, 1]; weighs the feature average only (eq. (2)).
        features: (B, G, C) embeddings e, finite.
        grid_min: (3,) metres, the grid's lower corner; voxel centres are
            ``grid_min + (index + 0.5) * voxel_size``.
        voxel_size: (3,) metres.
        grid_shape: (X, Y, Z) voxels per axis.
        cutoff: None (the release): every voxel of a Gaussian's cube counts. A number: also drop the
            cube voxels beyond this Mahalanobis radius (3 = 3 sigma): fewer pairs, faster, not the
            release's numbers.
        scale_multiplier: cube radius in sigmas (release 3). min_radius: smallest cube radius in
            voxels (release 1).
        weight_eps: the feature average is 0 where the weight sum is <= this (release 1e-8).
        opacity_threshold: Gaussians with opacity <= this are dropped (release 0).
        backend: ``'auto'`` (for CPU tensors the fused CPU kernel where it builds, else the
            chunked PyTorch path; for CUDA tensors the Triton engine where ``triton`` imports, else
            the chunked PyTorch path), ``'cpp'`` (the fused CPU kernel, error if unavailable),
            ``'triton'`` (CUDA tensors, or CPU tensors under ``TRITON_INTERPRET=1``) or ``'torch'``;
            None reads the ``LAGS_SPLAT_BACKEND`` environment variable (default auto).
        return_stats: also return a :class:`SplatStats` (density, weight sum, ungated features and
            the per-Gaussian integer structure; no gradients).

    Returns:
        occ (B, X, Y, Z) in [0, 1] and feat (B, C, X, Y, Z) (and the stats); float64 if any input is
        float64, otherwise float32 (bf16/fp16 inputs are upcast; autocast is disabled inside).
        ``feat`` comes in ``torch.channels_last_3d`` memory format (a view of the voxel-major
        accumulator; conv3d takes it as is, ``.contiguous()`` gives the default layout). Both are
        differentiable with respect to all five input tensors.

    Raises:
        TypeError / ValueError: naming the input, its dtype and shape or offending range: a
            non-float or misshaped tensor, NaN / inf in any input, scales below ``MIN_SCALE``,
            opacities outside [0, 1], zero-norm rotations, a bad grid or option value.
    """
    _check_inputs(means, scales, rotations, opacities, features, grid_shape)
    check_options(cutoff, scale_multiplier, min_radius, weight_eps, opacity_threshold)
    grid_shape = tuple(int(n) for n in grid_shape)
    inputs = (means, scales, rotations, opacities, features)
    dtype = _compute_dtype(inputs)
    device = means.device
    grid_min_t = _as_vector(grid_min, 'grid_min', device, dtype)
    voxel_size_t = _as_vector(voxel_size, 'voxel_size', device, dtype)
    if not (voxel_size_t > 0).all():
        raise ValueError(f'gaussian_splat: voxel_size must be > 0, got {voxel_size!r}')
    with torch.autocast(device_type=device.type, enabled=False):
        # features keep their dtype here: the Triton engine reads bf16 / fp16 as is (float32 sums);
        # splat_with_footprints casts them for the other engines.
        means, scales, rotations, opacities = (t.to(dtype) for t in inputs[:4])
        precision, cov_diag = gaussian_precision(scales, rotations)
        weight_scale = pdf_weight_scale(opacities, scales)
        with torch.no_grad():
            lo, size, centre, radius, kept = splat_footprints(
                means, scales, cov_diag, opacities, grid_min_t, voxel_size_t, grid_shape, cutoff,
                scale_multiplier, min_radius, opacity_threshold,
            )  # fmt: skip
        occ, feat, density, weight_sum = _splat(
            means, precision, weight_scale, features, lo, size, grid_min_t, voxel_size_t, grid_shape,
            cutoff, weight_eps=weight_eps, backend=backend,
        )  # fmt: skip
    if not return_stats:
        return occ, feat
    with torch.no_grad():
        valid = (weight_sum > weight_eps).unsqueeze(1)
        ungated = torch.where(valid, feat / torch.where(valid, occ.unsqueeze(1), 1.0), 0.0)
    return occ, feat, SplatStats(density, weight_sum, ungated, centre, radius, kept)


def _engine(backend: str, device: torch.device) -> str:
    """The engine for a resolved ``backend`` value and the tensors' device.

    ``auto`` on a non-CPU device is the Triton engine where ``triton`` imports, else the chunked
    PyTorch path (after one warning per process). ``triton`` on CPU tensors needs Triton's
    interpreter (``TRITON_INTERPRET=1``, the way its kernels are tested without a GPU).
    """
    if backend == 'auto' and device.type != 'cpu':
        if triton_engine.triton_available():
            return 'triton'
        triton_engine.warn_unavailable_once()
        return 'torch'
    if backend == 'triton':
        if device.type == 'cpu' and not triton_engine.interpreter_enabled():
            raise ValueError(
                "gaussian_splat: for CPU tensors the backend must be one of ('auto', 'cpp', 'torch'), got "
                f"'triton' (the Triton engine runs CUDA tensors; CPU tensors only under "
                f'{triton_engine.INTERPRET_ENV}=1, its interpreter)'
            )
        if not triton_engine.triton_available():
            raise RuntimeError(
                "gaussian_splat: backend 'triton' needs the triton package, which is not installed"
            )
    return backend


def splat_with_footprints(
    means: Tensor,
    precision: Tensor,
    weight_scale: Tensor,
    features: Tensor,
    lo: Tensor,
    size: Tensor,
    grid_min: Tensor,
    voxel_size: Tensor,
    grid_shape: tuple[int, int, int],
    cutoff: float | None,
    box_scan: bool = False,
    backend: str | None = None,
    weight_eps: float = RELEASE_WEIGHT_EPS,
) -> tuple[Tensor, Tensor]:
    """The splat given per-Gaussian footprint boxes (the public dispatch point of the op).

    Without a cutoff every voxel of each box counts (the release's cube, :func:`cube_footprint`);
    with one, only the box voxels within ``cutoff`` of the Gaussian, so a box larger than the
    cutoff ellipsoid's bounding box gives the same result at a higher cost
    (tools/benchmark_splat.py passes cube boxes to measure that).

    Args:
        means: (B, G, 3) metres. precision: (B, G, 3, 3) Sigma^-1 in m^-2.
        weight_scale: (B, G) ``alpha (2 pi)^(-3/2) / (s_x s_y s_z)`` in m^-3. features: (B, G, C),
            the dtype of ``means`` or a lower-precision float (cast to it, except by the Triton
            engine, which reads bf16 / fp16 as is and accumulates in the dtype of ``means``).
        lo, size: (B, G, 3) int64 footprint boxes (see :func:`cube_footprint`, :func:`tight_footprint`).
        grid_min, voxel_size: (3,) metres. grid_shape: (X, Y, Z). cutoff: Mahalanobis radius or None.
        box_scan: with a cutoff, False (default): walk each box's (x, y) columns and solve the
            z-interval inside the cutoff ellipsoid in closed form. True: test every voxel of the box
            (same result, more work; ``tools/benchmark_splat.py`` measures it). Without a cutoff
            every box voxel is visited anyway. The Triton engine tests every voxel of each brick a
            box touches either way.
        backend: see :func:`gaussian_splat`.
        weight_eps: the feature average is 0 where the weight sum is <= this.

    Returns:
        occ (B, X, Y, Z), feat (B, C, X, Y, Z).
    """
    occ, feat, _, _ = _splat(
        means, precision, weight_scale, features, lo, size, grid_min, voxel_size, grid_shape, cutoff,
        box_scan=box_scan, backend=backend, weight_eps=weight_eps,
    )  # fmt: skip
    return occ, feat


def _splat(
    means, precision, weight_scale, features, lo, size, grid_min, voxel_size, grid_shape, cutoff,
    box_scan=False, backend=None, weight_eps=RELEASE_WEIGHT_EPS,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:  # fmt: skip
    """:func:`splat_with_footprints` plus density and weight sum (B, X, Y, Z), without gradients."""
    backend = _engine(resolve_backend(backend), means.device)
    # The Triton engine reads bf16 / fp16 features as is (float32 sums); the others take the compute dtype.
    half_in_float32 = features.dtype in (torch.float16, torch.bfloat16) and means.dtype == torch.float32
    if not (backend == 'triton' and half_in_float32):
        features = features.to(means.dtype)
    inputs = SplatInputs(
        means, precision, weight_scale, features, lo, size, grid_min, voxel_size, grid_shape, cutoff
    )
    if backend == 'triton':
        return triton_engine.splat_triton(inputs, weight_eps=weight_eps)
    if backend == 'cpp' and means.device.type != 'cpu':
        raise ValueError(
            f"gaussian_splat: backend 'cpp' is the fused CPU kernel; got tensors on {means.device}"
        )
    kernel = None
    if backend != 'torch' and means.device.type == 'cpu':
        kernel = load_splat_kernel(required=backend == 'cpp')
    plan = build_plan(inputs, box_scan, kernel)
    return _GaussianSplatFunction.apply(*inputs.flat_gaussians(), plan, float(weight_eps))
