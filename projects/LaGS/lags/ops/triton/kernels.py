"""Triton kernels of the splat (imported only when the Triton engine runs; needs ``triton``).

One program owns one voxel brick (``BRICK_X x BRICK_Y x BRICK_Z`` voxels, powers of two) of one
batch element and walks the brick's list of Gaussians (CSR ``offsets`` / ``members``, built with
torch ops in :mod:`.plan`), evaluating the box test (and, with a cutoff, the Mahalanobis test) at
every voxel of the brick at once (a block of ``BRICK_X * BRICK_Y * BRICK_Z`` lanes; the forward
takes 16 Gaussians at a time), so nothing per (Gaussian, voxel) pair is ever stored. Sums are kept
in registers in the accumulation dtype (float32, or float64 for float64 inputs) whatever the
feature dtype (bf16 / fp16 features are upcast on load).

* forward: grid (bricks, channel blocks). Each program takes its brick's Gaussians 16 at a time:
  the Mahalanobis test, ``g`` and ``w`` as (16 Gaussians x brick voxels) tiles, the occupancy and
  weight sums as reductions over the Gaussian axis, and ``sum w e`` (its ``BLOCK_C`` channels) as a
  ``tl.dot`` of the weight tile with the (16 x BLOCK_C) features, in IEEE float32 (float64 for
  float64 inputs), not TF32. It writes the finished ``occ`` and ``feat`` (plus the sums the backward
  needs) once: no atomics. Every channel block of a brick recomputes the geometry (cheap against
  the C-wide work).
* backward: grid (bricks,). Each program recomputes its pairs one Gaussian at a time, reduces the
  Gaussian's contributions over the brick's voxels, then adds them to the per-Gaussian gradients
  with one atomic add per value per (Gaussian, brick) pair: ``dL/de_i`` (C values) and, packed into
  one reduction and one vector atomic, ``dL/dk_i`` and the 9 moments that give ``dL/dmu_i`` and
  ``dL/dSigma_i^-1``. A Gaussian reaches only a handful of bricks, so the atomics are few (about
  ``C + 10`` per pair instead of per voxel) and barely contended. The price: float32 gradients whose
  last bits depend on the order the atomics land in (not bitwise reproducible).

The kernels avoid libdevice (the interpreter, ``TRITON_INTERPRET=1``, has no extern functions):
``log1p`` and ``expm1`` are computed with the exact-rounding-error corrections of Goldberg / Kahan.
"""

from __future__ import annotations

import triton
import triton.language as tl

#: Columns of the packed per-Gaussian parameter rows: mu (x, y, z), the precision's upper
#: triangle (xx, xy, xz, yy, yz, zz) in m^-2 and the weight scale k = alpha / (s_x s_y s_z).
PARAM_COLUMNS = tl.constexpr(10)
#: Columns of the per-Gaussian box rows (int32): first and last voxel index per axis.
BOX_COLUMNS = tl.constexpr(6)
#: Columns of the per-Gaussian sums of the backward: dL/dk, sum dq d (3), sum dq d d^T (upper
#: triangle, 6), padded to a power of two for the packed reduction.
SUM_COLUMNS = 16
SUMS_USED = tl.constexpr(10)
#: Entries of the grid constants vector: grid_min (3), voxel_size (3), cutoff**2 (inf: no cutoff,
#: every box voxel counts), weight_eps (the feature average is 0 where the weight sum is <= it).
GRID_CONSTANTS = 8


@triton.jit
def _log1p_neg(g):
    """log(1 - g) for 0 <= g < 1, accurate also where 1 - g rounds (Goldberg's correction)."""
    u = 1.0 - g
    safe = tl.where(u == 1.0, 0.5, u)
    return tl.where(u == 1.0, -g, tl.log(safe) * (-g) / (safe - 1.0))


@triton.jit
def _one_minus_exp(x):
    """1 - exp(x) = -expm1(x) for x <= 0, accurate near 0 (Kahan's correction)."""
    u = tl.exp(x)
    safe = tl.where((u == 1.0) | (u == 0.0), 0.5, u)
    corrected = -(safe - 1.0) * x / tl.log(safe)
    return tl.where(u == 1.0, -x, tl.where(u == 0.0, 1.0, corrected))


@triton.jit
def _brick_voxels(
    brick, NX, NY, NZ, NBX, NBY, NBZ, BRICK_X: tl.constexpr, BRICK_Y: tl.constexpr, BRICK_Z: tl.constexpr
):
    """Voxel indices (x, y, z), flat index over (B, X, Y, Z) and in-grid mask of a brick's lanes."""
    per_batch = NBX * NBY * NBZ
    batch = brick // per_batch
    rest = brick - batch * per_batch
    bx = rest // (NBY * NBZ)
    by = (rest // NBZ) % NBY
    bz = rest % NBZ
    lane = tl.arange(0, BRICK_X * BRICK_Y * BRICK_Z)
    x = bx * BRICK_X + lane // (BRICK_Y * BRICK_Z)
    y = by * BRICK_Y + (lane // BRICK_Z) % BRICK_Y
    z = bz * BRICK_Z + lane % BRICK_Z
    valid = (x < NX) & (y < NY) & (z < NZ)
    flat = ((batch.to(tl.int64) * NX + x) * NY + y) * NZ + z
    return x, y, z, flat, valid


@triton.jit
def _pair_terms(params_ptr, boxes_ptr, gaussian, x, y, z, cx, cy, cz, valid, cutoff_sq):
    """Offsets, q, g and the inside mask of one Gaussian at a brick's voxel centres, and its k."""
    row = params_ptr + gaussian.to(tl.int64) * PARAM_COLUMNS
    brow = boxes_ptr + gaussian.to(tl.int64) * BOX_COLUMNS
    dx = cx - tl.load(row + 0)
    dy = cy - tl.load(row + 1)
    dz = cz - tl.load(row + 2)
    q = (
        tl.load(row + 3) * dx * dx
        + tl.load(row + 6) * dy * dy
        + tl.load(row + 8) * dz * dz
        + 2.0 * (tl.load(row + 4) * dx * dy + tl.load(row + 5) * dx * dz + tl.load(row + 7) * dy * dz)
    )
    in_box = (
        (x >= tl.load(brow + 0))
        & (x <= tl.load(brow + 3))
        & (y >= tl.load(brow + 1))
        & (y <= tl.load(brow + 4))
        & (z >= tl.load(brow + 2))
        & (z <= tl.load(brow + 5))
    )
    inside = valid & in_box & (q <= cutoff_sq)
    g = tl.where(inside, tl.exp(-0.5 * tl.where(inside, q, 0.0)), 0.0)
    return dx, dy, dz, g, inside, tl.load(row + 9)


@triton.jit
def _chunk_terms(
    params_ptr,
    boxes_ptr,
    members_ptr,
    j,
    stop,
    x,
    y,
    z,
    cx,
    cy,
    cz,
    valid,
    cutoff_sq,
    GAUSSIANS: tl.constexpr,
):
    """One chunk of a brick's Gaussians against all its voxels: (GAUSSIANS, voxels) tiles.

    Returns the Gaussian indices (GAUSSIANS,), whether each is a real list entry, the offsets
    ``x_voxel - mu`` (dx, dy, dz), g (0 outside the cutoff), the inside mask and k (GAUSSIANS,).
    """
    slot = j + tl.arange(0, GAUSSIANS)
    listed = slot < stop
    gaussian = tl.load(members_ptr + slot, mask=listed, other=0)
    row = params_ptr + gaussian.to(tl.int64) * PARAM_COLUMNS
    brow = boxes_ptr + gaussian.to(tl.int64) * BOX_COLUMNS
    dx = cx[None, :] - tl.load(row + 0, mask=listed, other=0.0)[:, None]
    dy = cy[None, :] - tl.load(row + 1, mask=listed, other=0.0)[:, None]
    dz = cz[None, :] - tl.load(row + 2, mask=listed, other=0.0)[:, None]
    pxx = tl.load(row + 3, mask=listed, other=0.0)[:, None]
    pxy = tl.load(row + 4, mask=listed, other=0.0)[:, None]
    pxz = tl.load(row + 5, mask=listed, other=0.0)[:, None]
    pyy = tl.load(row + 6, mask=listed, other=0.0)[:, None]
    pyz = tl.load(row + 7, mask=listed, other=0.0)[:, None]
    pzz = tl.load(row + 8, mask=listed, other=0.0)[:, None]
    q = pxx * dx * dx + pyy * dy * dy + pzz * dz * dz + 2.0 * (pxy * dx * dy + pxz * dx * dz + pyz * dy * dz)
    in_x = (x[None, :] >= tl.load(brow + 0, mask=listed, other=1)[:, None]) & (
        x[None, :] <= tl.load(brow + 3, mask=listed, other=0)[:, None]
    )
    in_y = (y[None, :] >= tl.load(brow + 1, mask=listed, other=1)[:, None]) & (
        y[None, :] <= tl.load(brow + 4, mask=listed, other=0)[:, None]
    )
    in_z = (z[None, :] >= tl.load(brow + 2, mask=listed, other=1)[:, None]) & (
        z[None, :] <= tl.load(brow + 5, mask=listed, other=0)[:, None]
    )
    inside = in_x & in_y & in_z & valid[None, :] & (q <= cutoff_sq)
    g = tl.where(inside, tl.exp(-0.5 * tl.where(inside, q, 0.0)), 0.0)
    k = tl.load(row + 9, mask=listed, other=0.0)
    return gaussian, listed, dx, dy, dz, g, inside, k


@triton.jit
def splat_forward_kernel(
    params_ptr, boxes_ptr, features_ptr, grid_ptr, brick_order_ptr, offsets_ptr, members_ptr,
    occ_ptr, log_free_ptr, zero_factors_ptr, denom_ptr, density_ptr, feat_ptr,
    C, NX, NY, NZ, NBX, NBY, NBZ,
    BRICK_X: tl.constexpr, BRICK_Y: tl.constexpr, BRICK_Z: tl.constexpr, BLOCK_C: tl.constexpr,
    GAUSSIANS: tl.constexpr,
):  # fmt: skip
    """Eqs. (1)-(2) for one brick and one block of channels; see the module docstring."""
    brick = tl.load(brick_order_ptr + tl.program_id(0))
    channel = tl.program_id(1) * BLOCK_C + tl.arange(0, BLOCK_C)
    channel_ok = channel < C
    x, y, z, flat, valid = _brick_voxels(brick, NX, NY, NZ, NBX, NBY, NBZ, BRICK_X, BRICK_Y, BRICK_Z)
    cutoff_sq = tl.load(grid_ptr + 6)
    cx = tl.load(grid_ptr + 0) + (x.to(cutoff_sq.dtype) + 0.5) * tl.load(grid_ptr + 3)
    cy = tl.load(grid_ptr + 1) + (y.to(cutoff_sq.dtype) + 0.5) * tl.load(grid_ptr + 4)
    cz = tl.load(grid_ptr + 2) + (z.to(cutoff_sq.dtype) + 0.5) * tl.load(grid_ptr + 5)
    weight_eps = tl.load(grid_ptr + 7)
    zero = cx * 0.0  # accumulators in the compute dtype of the geometry
    log_free = zero
    zero_factors = zero
    denom = zero
    density = zero
    numer = zero[:, None] * channel[None, :].to(cx.dtype)
    start = tl.load(offsets_ptr + brick)
    stop = tl.load(offsets_ptr + brick + 1)
    for j in range(start, stop, GAUSSIANS):
        gaussian, listed, dx, dy, dz, g, inside, k = _chunk_terms(
            params_ptr, boxes_ptr, members_ptr, j, stop, x, y, z, cx, cy, cz, valid, cutoff_sq, GAUSSIANS
        )
        is_zero = g >= 1.0
        log_free += tl.sum(_log1p_neg(tl.where(is_zero, 0.0, g)), 0)
        zero_factors += tl.sum(is_zero.to(cx.dtype), 0)
        w = k[:, None] * g  # (GAUSSIANS, voxels)
        denom += tl.sum(w, 0)
        density += tl.sum(g, 0)
        e = tl.load(
            features_ptr + gaussian.to(tl.int64)[:, None] * C + channel[None, :],
            mask=listed[:, None] & channel_ok[None, :], other=0.0,
        ).to(cx.dtype)  # fmt: skip
        numer += tl.dot(tl.trans(w), e, input_precision='ieee')  # sum_i w_iv e_i
    occ = tl.where(zero_factors > 0, 1.0, _one_minus_exp(log_free))
    scale = tl.where(denom > weight_eps, occ / tl.where(denom > weight_eps, denom, 1.0), 0.0)
    out = flat[:, None] * C + channel[None, :]
    tl.store(feat_ptr + out, numer * scale[:, None], mask=valid[:, None] & channel_ok[None, :])
    first = valid & ((flat * 0 + tl.program_id(1)) == 0)
    tl.store(occ_ptr + flat, occ, mask=first)
    tl.store(log_free_ptr + flat, log_free, mask=first)
    tl.store(zero_factors_ptr + flat, zero_factors, mask=first)
    tl.store(denom_ptr + flat, denom, mask=first)
    tl.store(density_ptr + flat, density, mask=first)


@triton.jit
def splat_backward_kernel(
    params_ptr, boxes_ptr, features_ptr, grid_ptr, brick_order_ptr, offsets_ptr, members_ptr,
    occ_ptr, log_free_ptr, zero_factors_ptr, denom_ptr, feat_ptr, grad_occ_ptr, grad_feat_ptr,
    grad_features_ptr, sums_ptr,
    C, NX, NY, NZ, NBX, NBY, NBZ,
    BRICK_X: tl.constexpr, BRICK_Y: tl.constexpr, BRICK_Z: tl.constexpr, BLOCK_C: tl.constexpr,
    NUM_CHANNEL_BLOCKS: tl.constexpr, SUM_COLUMNS: tl.constexpr,
):  # fmt: skip
    """dL/d(e_i, k_i) and the moment sums of dL/d(mu_i, Sigma_i^-1) from one brick (atomic adds).

    One Gaussian at a time, not chunks as in the forward: the backward keeps more per-voxel state,
    and (Gaussians x voxels) tiles of it spill registers (measured with ptxas for sm_90).
    """
    brick = tl.load(brick_order_ptr + tl.program_id(0))
    lanes = tl.arange(0, BLOCK_C)
    x, y, z, flat, valid = _brick_voxels(brick, NX, NY, NZ, NBX, NBY, NBZ, BRICK_X, BRICK_Y, BRICK_Z)
    cutoff_sq = tl.load(grid_ptr + 6)
    cx = tl.load(grid_ptr + 0) + (x.to(cutoff_sq.dtype) + 0.5) * tl.load(grid_ptr + 3)
    cy = tl.load(grid_ptr + 1) + (y.to(cutoff_sq.dtype) + 0.5) * tl.load(grid_ptr + 4)
    cz = tl.load(grid_ptr + 2) + (z.to(cutoff_sq.dtype) + 0.5) * tl.load(grid_ptr + 5)
    occ = tl.load(occ_ptr + flat, mask=valid, other=0.0)
    denom = tl.load(denom_ptr + flat, mask=valid, other=0.0)
    log_free = tl.load(log_free_ptr + flat, mask=valid, other=0.0)
    zero_factors = tl.load(zero_factors_ptr + flat, mask=valid, other=0.0)
    grad_occ = tl.load(grad_occ_ptr + flat, mask=valid, other=0.0)
    # <dL/dfeat, numer / denom> = <dL/dfeat, feat> / occ (occ > 0 wherever denom > 0).
    dot = cx * 0.0
    for cb in range(NUM_CHANNEL_BLOCKS):
        channel = cb * BLOCK_C + lanes
        at = flat[:, None] * C + channel[None, :]
        ok = valid[:, None] & (channel < C)[None, :]
        dot += tl.sum(
            tl.load(grad_feat_ptr + at, mask=ok, other=0.0) * tl.load(feat_ptr + at, mask=ok, other=0.0), 1
        )
    grad_dot_avg = dot / tl.where(occ > 0, occ, 1.0)
    weight_eps = tl.load(grid_ptr + 7)
    gated = denom > weight_eps
    ratio = tl.where(gated, occ / tl.where(gated, denom, 1.0), 0.0)  # d feat / d numer
    grad_denom = -ratio * grad_dot_avg
    grad_occ_total = grad_occ + grad_dot_avg  # dL/docc through both outputs
    free_all = tl.exp(log_free)
    if NUM_CHANNEL_BLOCKS == 1:  # dL/dnumer of the whole brick stays in registers
        at = flat[:, None] * C + lanes[None, :]
        ok = valid[:, None] & (lanes < C)[None, :]
        grad_numer = tl.load(grad_feat_ptr + at, mask=ok, other=0.0) * ratio[:, None]
    start = tl.load(offsets_ptr + brick)
    stop = tl.load(offsets_ptr + brick + 1)
    for j in range(start, stop):
        gaussian = tl.load(members_ptr + j)
        dx, dy, dz, g, inside, k = _pair_terms(
            params_ptr, boxes_ptr, gaussian, x, y, z, cx, cy, cz, valid, cutoff_sq
        )
        if tl.max(inside.to(tl.int32), 0) > 0:
            w = k * g
            row = gaussian.to(tl.int64) * C
            # dL/dw_v = <dL/dnumer_v, e_i> + dL/ddenom_v; dL/de_i = sum_v w_v dL/dnumer_v.
            grad_w = grad_denom
            if NUM_CHANNEL_BLOCKS == 1:
                e = tl.load(features_ptr + row + lanes, mask=lanes < C, other=0.0).to(cx.dtype)
                grad_w += tl.sum(grad_numer * e[None, :], 1)
                tl.atomic_add(
                    grad_features_ptr + row + lanes, tl.sum(w[:, None] * grad_numer, 0), mask=lanes < C
                )
            else:
                for block in range(NUM_CHANNEL_BLOCKS):  # a loop, not unrolled: the tiles come from L1
                    channel = block * BLOCK_C + lanes
                    at = flat[:, None] * C + channel[None, :]
                    ok = valid[:, None] & (channel < C)[None, :]
                    tile = tl.load(grad_feat_ptr + at, mask=ok, other=0.0) * ratio[:, None]
                    e = tl.load(features_ptr + row + channel, mask=channel < C, other=0.0).to(cx.dtype)
                    grad_w += tl.sum(tile * e[None, :], 1)
                    tl.atomic_add(
                        grad_features_ptr + row + channel, tl.sum(w[:, None] * tile, 0), mask=channel < C
                    )
            grad_k = tl.where(inside, grad_w * g, 0.0)  # dL/dk_i = sum_v dL/dw_v g_v
            is_zero = g >= 1.0
            others = tl.where(
                is_zero,
                tl.where(zero_factors == 1.0, free_all, 0.0),
                tl.where(zero_factors == 0.0, tl.exp(log_free - _log1p_neg(tl.where(is_zero, 0.0, g))), 0.0),
            )
            grad_q = tl.where(inside, -0.5 * g * (grad_occ_total * others + grad_w * k), 0.0)
            # q = d^T P d, d = x - mu: dq/dmu = -2 P d, dq/dP = d d^T (P applied per Gaussian later).
            # The SUMS_USED per-voxel terms go into one (voxels, SUM_COLUMNS) tile: one reduction over the
            # brick (one barrier) and one vector atomic instead of ten of each.
            col = tl.arange(0, SUM_COLUMNS)[None, :]
            dx2, dy2, dz2 = dx[:, None], dy[:, None], dz[:, None]
            basis = (
                (col == 1) * dx2 + (col == 2) * dy2 + (col == 3) * dz2
                + (col == 4) * (dx2 * dx2) + (col == 5) * (dx2 * dy2) + (col == 6) * (dx2 * dz2)
                + (col == 7) * (dy2 * dy2) + (col == 8) * (dy2 * dz2) + (col == 9) * (dz2 * dz2)
            )  # fmt: skip
            packed = grad_q[:, None] * basis + (col == 0) * grad_k[:, None]
            lanes_sum = tl.arange(0, SUM_COLUMNS)
            tl.atomic_add(
                sums_ptr + gaussian.to(tl.int64) * SUM_COLUMNS + lanes_sum,
                tl.sum(packed, 0),
                mask=lanes_sum < SUMS_USED,
            )
