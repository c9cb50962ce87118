"""The Triton engine of ``gaussian_splat``: the autograd Function around :mod:`.kernels`."""

from __future__ import annotations

import math

import torch
import triton
from torch import Tensor

from ..splat_io import SplatInputs, voxel_volumes
from . import kernels
from .plan import BRICK_SHAPE, BrickPlan, build_brick_plan

#: Channels per program of the forward (one block of the feature accumulator per program) and per
#: step of the backward's channel loop; 32 covers the S2GO features (C = 18) in one block. At least
#: MIN_BLOCK_CHANNELS, the smallest side of a ``tl.dot``.
BLOCK_CHANNELS = 32
MIN_BLOCK_CHANNELS = 16
#: Gaussians per step of the forward: a (16 x 256) tile of weights times (16 x C) features per
#: ``tl.dot`` (16 is the smallest side of a ``tl.dot``).
CHUNK_GAUSSIANS = 16
#: Warps per program: 8 warps = 256 threads, one per voxel of a brick. Measured with ptxas for
#: sm_90 (float32, C <= 32): forward 149 registers, no spills; backward 255 registers, 32 bytes of
#: spills per thread (4 warps: 170 / 0 and 255 / 1.7 KiB).
NUM_WARPS = 8
#: Upper triangle (xx, xy, xz, yy, yz, zz) of a row-major 3 x 3 matrix, as the kernels read it.
_UPPER = [0, 1, 2, 4, 5, 8]
#: The 9 entries of the symmetric moment matrix from its upper triangle (sum columns 4..9).
_SYMMETRIC = [4, 5, 6, 5, 7, 8, 6, 8, 9]


def _channel_block(channels: int) -> int:
    return max(MIN_BLOCK_CHANNELS, min(BLOCK_CHANNELS, 1 << max(channels - 1, 0).bit_length()))


def _launch_constants(plan: BrickPlan, channels: int) -> dict:
    nbx, nby, nbz = plan.bricks_per_axis
    nx, ny, nz = plan.grid_shape
    bx, by, bz = plan.brick
    return dict(
        C=channels, NX=nx, NY=ny, NZ=nz, NBX=nbx, NBY=nby, NBZ=nbz,
        BRICK_X=bx, BRICK_Y=by, BRICK_Z=bz, BLOCK_C=_channel_block(channels), num_warps=NUM_WARPS,
    )  # fmt: skip


class TritonSplatFunction(torch.autograd.Function):
    """Splat over bricks; inputs flattened over (B, G), as ``_GaussianSplatFunction`` takes them.

    forward(means (N, 3), precision (N, 3, 3), weight_scale (N,), features (N, C), boxes (N, 6) int32
    first / last voxel per axis, grid (8,) grid_min, voxel_size, cutoff**2 (inf: none), weight_eps,
    plan) -> occ (B, X, Y, Z), feat (B, C, X, Y, Z) channels-last, and without gradients density and
    weight sum (B, X, Y, Z), in the dtype of ``means`` (float32 / float64; ``features`` may be
    bf16 / fp16, accumulated in that dtype).
    """

    @staticmethod
    def forward(ctx, means, precision, weight_scale, features, boxes, grid, plan: BrickPlan):
        dtype = means.dtype
        channels = features.shape[1]
        params = torch.cat(
            (means, precision.flatten(1)[:, _UPPER], weight_scale.unsqueeze(1)), 1
        ).contiguous()
        total_voxels = plan.batch_size * plan.grid_shape[0] * plan.grid_shape[1] * plan.grid_shape[2]
        occ, log_free, zero_factors, denom, density = (
            torch.empty(total_voxels, dtype=dtype, device=means.device) for _ in range(5)
        )
        feat = torch.empty(total_voxels, channels, dtype=dtype, device=means.device)
        consts = _launch_constants(plan, channels)
        launch = (plan.num_bricks, max(1, -(-channels // consts['BLOCK_C'])))  # C = 0: occupancy only
        kernels.splat_forward_kernel[launch](
            params, boxes, features, grid, plan.order, plan.offsets, plan.members,
            occ, log_free, zero_factors, denom, density, feat, GAUSSIANS=CHUNK_GAUSSIANS, **consts,
        )  # fmt: skip
        ctx.plan = plan
        ctx.save_for_backward(
            params, boxes, features, grid, precision, occ, log_free, zero_factors, denom, feat
        )
        return voxel_volumes(ctx, plan.batch_size, plan.grid_shape, occ, feat, density, denom)

    @staticmethod
    def backward(ctx, grad_occ, grad_feat, _grad_density, _grad_weight_sum):
        plan: BrickPlan = ctx.plan
        params, boxes, features, grid, precision, occ, log_free, zero_factors, denom, feat = ctx.saved_tensors
        dtype, channels = occ.dtype, features.shape[1]
        grad_occ = torch.zeros_like(occ) if grad_occ is None else grad_occ.reshape(-1).to(dtype).contiguous()
        if grad_feat is None:
            grad_feat = torch.zeros_like(feat)
        else:  # voxel-major (V, C); a copy only if the incoming gradient is not channels-last
            grad_feat = grad_feat.permute(0, 2, 3, 4, 1).reshape(-1, channels).to(dtype).contiguous()
        num = params.shape[0]
        grad_features = torch.zeros(num, channels, dtype=dtype, device=occ.device)
        sums = torch.zeros(num, kernels.SUM_COLUMNS, dtype=dtype, device=occ.device)
        consts = _launch_constants(plan, channels)
        kernels.splat_backward_kernel[(plan.num_bricks,)](
            params, boxes, features, grid, plan.order, plan.offsets, plan.members,
            occ, log_free, zero_factors, denom, feat, grad_occ, grad_feat, grad_features, sums,
            NUM_CHANNEL_BLOCKS=max(1, -(-channels // consts['BLOCK_C'])), SUM_COLUMNS=kernels.SUM_COLUMNS,
            **consts,
        )  # fmt: skip
        grad_scale = sums[:, 0]
        grad_means = -2.0 * torch.einsum('gab,gb->ga', precision, sums[:, 1:4])
        grad_prec = sums[:, _SYMMETRIC].view(num, 3, 3)
        needs = ctx.needs_input_grad
        return (
            grad_means if needs[0] else None,
            grad_prec if needs[1] else None,
            grad_scale if needs[2] else None,
            grad_features.to(features.dtype) if needs[3] else None,
            None,
            None,
            None,
        )


def _check_kernel_mode(device: torch.device) -> None:
    """CPU tensors need the kernels compiled for Triton's interpreter (decided at their import)."""
    interpreted = not isinstance(kernels.splat_forward_kernel, triton.runtime.JITFunction)
    if device.type == 'cpu' and not interpreted:
        raise RuntimeError(
            'gaussian_splat (triton): CPU tensors need the Triton interpreter, but the kernels were '
            'imported without TRITON_INTERPRET=1; set it before the first Triton splat of the process'
        )


def splat_triton(
    inputs: SplatInputs, brick: tuple[int, int, int] = BRICK_SHAPE, weight_eps: float = 1e-8
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``splat_with_footprints`` on the Triton engine (same inputs and returns).

    Args:
        inputs: see :class:`SplatInputs`; ``means`` float32 or float64 (the compute dtype),
            ``features`` the compute dtype or bf16 / fp16 (read as is, accumulated in the compute
            dtype). A ``cutoff`` of None: every box voxel counts.
        brick: voxels per brick (powers of two), see :mod:`.plan`.
        weight_eps: the feature average is 0 where the weight sum is <= this (the caller passes the
            release's 1e-8 from the op's options).

    Returns:
        occ (B, X, Y, Z), feat (B, C, X, Y, Z) (channels-last memory), density and weight sum
        (B, X, Y, Z) without gradients, in the compute dtype.
    """
    bsz, num, _ = inputs.features.shape
    means, lo, cutoff = inputs.means, inputs.lo, inputs.cutoff
    dtype = means.dtype
    _check_kernel_mode(means.device)
    plan = build_brick_plan(lo, inputs.size, bsz, inputs.grid_shape, brick)
    boxes = torch.cat((lo, lo + inputs.size - 1), -1).reshape(bsz * num, 6).to(torch.int32).contiguous()
    grid = torch.cat(
        (
            inputs.grid_min.to(dtype),
            inputs.voxel_size.to(dtype),
            torch.tensor(
                [math.inf if cutoff is None else float(cutoff) ** 2, float(weight_eps)],
                dtype=dtype,
                device=means.device,
            ),
        )
    ).contiguous()
    return TritonSplatFunction.apply(*inputs.flat_gaussians(), boxes, grid, plan)
