"""Voxel pooling of the LSS pseudo point cloud ``P = F (x) D`` into a dense voxel volume.

Two steps, so that the geometry work is done once per batch of camera geometry:

1. :func:`build_pooling_plan` turns the frustum points ``(B, N, D, h, w, 3)`` into a
   :class:`LSSPoolingPlan`: for every pseudo point that falls inside the grid, its index in the
   depth tensor, its feature cell and its voxel, sorted by voxel. The voxel index is the release's
   ``((p - grid_min) / voxel_size).to(int64)`` in float32, truncation toward zero (``floor`` is an
   option, :func:`voxel_coords`); points with an index outside ``[0, shape)`` are dropped, not
   clamped (points behind the camera cannot occur: depth bins are positive).
2. :func:`lss_voxel_pool` sums ``depth[b, n, k, r, c] * context[b, n, :, r, c]`` into each voxel: a
   plain sum (no mean, no normalisation), as the release's ``bev_pool_v2``; empty voxels are 0.

The pure-PyTorch implementation never materialises the ``(points, C)`` outer product as a whole:
it works in chunks of ``chunk_size`` points (gather the feature rows, scale by the depth
probability, ``index_add_`` into the volume) and its own backward recomputes the gathers instead
of keeping them for autograd. bev_pool-style fused kernels (one CUDA thread block per voxel
interval) fit behind the same call: ``LSS_POOL_IMPLS`` maps implementation names to functions of
the signature of ``_pool_pytorch``; the view transformer picks one by name (``pool_impl``). Only
``'pytorch'`` exists today; it runs on every device. On CUDA nothing is moved to the CPU (the
plan is built on the points' device, the pooling runs where ``depth`` and ``context`` are), the
gathers and ``index_add_`` are single kernels per chunk, and ``index_add_`` accumulates with
atomics: float32 sums may differ in the last bits from run to run, float64 ones hardly.
"""

from dataclasses import dataclass
from types import MappingProxyType

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from ...structures import GridSpec


@dataclass(frozen=True)
class LSSPoolingPlan:
    """Pooling indices for one batch of camera geometry (all int64, ``M`` = kept points).

    Attributes:
        point_index: ``(M,)`` flat index into the depth tensor ``(B, N, D, h, w)``.
        pixel_index: ``(M,)`` flat index into the feature cells ``(B, N, h, w)``.
        voxel_index: ``(M,)`` flat index into the voxels ``(B, X, Y, Z)``, ascending.
        depth_shape: ``(B, N, D, h, w)`` the plan was built for.
        grid_shape: ``(X, Y, Z)``.
    """

    point_index: Tensor
    pixel_index: Tensor
    voxel_index: Tensor
    depth_shape: tuple[int, int, int, int, int]
    grid_shape: tuple[int, int, int]

    @property
    def num_points(self) -> int:
        """Number of pseudo points inside the grid."""
        return int(self.point_index.numel())


#: How a point's voxel coordinate ``(p - grid_min) / voxel_size`` becomes an index: the release's
#: truncation toward zero (``.to(int64)``: up to one voxel below the grid's lower faces lands in voxel
#: 0), or ``floor`` (every voxel covers exactly its half-open cell).
VOXEL_ROUNDINGS = ('trunc', 'floor')


def voxel_coords(
    points: Tensor,
    grid_min: tuple[float, float, float],
    voxel_size: tuple[float, float, float],
    grid_shape: tuple[int, int, int],
    rounding: str = 'trunc',
) -> tuple[Tensor, Tensor]:
    """Integer voxel coordinate of every point, and whether it is inside the grid.

    The division runs in the dtype of ``points`` (float32 from :func:`lss_frustum_points`, with
    ``grid_min`` and ``voxel_size`` rounded to it, as the release's float32 buffers):
    ``idx = round((p - grid_min) / voxel_size)`` with ``round`` given by ``rounding``.

    Args:
        points: ``(..., 3)`` positions in metres of the grid frame (x, y, z).
        grid_min: grid corner in metres.
        voxel_size: voxel edge lengths in metres.
        grid_shape: ``(X, Y, Z)`` voxel counts.
        rounding: a key of ``VOXEL_ROUNDINGS``.

    Returns:
        ``coords`` int64 ``(..., 3)`` (x, y, z) and ``inside`` bool ``(...)``: ``0 <= coords <
        grid_shape`` on all three axes (the only filter).
    """
    if rounding not in VOXEL_ROUNDINGS:
        raise ValueError(f'voxel rounding {rounding!r} is unknown; allowed: {VOXEL_ROUNDINGS}')
    if points.shape[-1] != 3 or not points.is_floating_point():
        raise ValueError(f'points must be floating (..., 3), got {tuple(points.shape)} {points.dtype}')
    gmin = torch.as_tensor(grid_min, dtype=points.dtype, device=points.device)
    vsize = torch.as_tensor(voxel_size, dtype=points.dtype, device=points.device)
    rel = (points - gmin) / vsize
    if rounding == 'floor':
        rel = rel.floor()
    coords = rel.to(torch.int64)  # truncation toward zero
    shape = torch.as_tensor(grid_shape, dtype=torch.int64, device=points.device)
    inside = ((coords >= 0) & (coords < shape)).all(dim=-1)
    return coords, inside


def build_pooling_plan(points: Tensor, grid: GridSpec, rounding: str = 'trunc') -> LSSPoolingPlan:
    """Voxel of every pseudo point inside the grid.

    Args:
        points: ``(B, N, D, h, w, 3)`` positions in metres of the grid frame (float32 from
            :func:`lss_frustum_points`; see :func:`voxel_coords` for the arithmetic).
        grid: the voxel grid (its corner ``min``, ``voxel_size`` and ``shape``).
        rounding: ``'trunc'`` (the release) or ``'floor'`` (see ``VOXEL_ROUNDINGS``).

    Returns:
        The :class:`LSSPoolingPlan`; points with any index outside ``[0, shape)`` are dropped.
    """
    if points.dim() != 6 or points.shape[-1] != 3:
        raise ValueError(f'points must have shape (B, N, D, h, w, 3), got {tuple(points.shape)}')
    bsz, ncam, nbin, h, w, _ = points.shape
    grid_shape = grid.shape
    coords, inside = voxel_coords(points.reshape(-1, 3), grid.min, grid.voxel_size, grid_shape, rounding)
    point_index = inside.nonzero(as_tuple=True)[0]
    coords = coords[point_index]
    batch = point_index // (ncam * nbin * h * w)
    nx, ny, nz = grid_shape
    voxel_index = ((batch * nx + coords[:, 0]) * ny + coords[:, 1]) * nz + coords[:, 2]
    # Sorted by voxel: contiguous writes for index_add_ and intervals for a fused kernel.
    voxel_index, order = torch.sort(voxel_index, stable=True)
    point_index = point_index[order]
    hw = h * w
    pixel_index = (point_index // (nbin * hw)) * hw + point_index % hw
    return LSSPoolingPlan(
        point_index=point_index,
        pixel_index=pixel_index,
        voxel_index=voxel_index,
        depth_shape=(bsz, ncam, nbin, h, w),
        grid_shape=tuple(int(s) for s in grid_shape),
    )


class _VoxelPoolFunction(torch.autograd.Function):
    """Chunked gather-scale-``index_add_`` with a backward that recomputes the gathers."""

    @staticmethod
    def forward(
        ctx,
        depth_flat: Tensor,  # (B*N*D*h*w,)
        context_rows: Tensor,  # (B*N*h*w, C)
        point_index: Tensor,
        pixel_index: Tensor,
        voxel_index: Tensor,
        num_voxels: int,
        chunk_size: int,
    ) -> Tensor:
        out = context_rows.new_zeros(num_voxels, context_rows.shape[1])
        for start in range(0, point_index.numel(), chunk_size):
            sl = slice(start, start + chunk_size)
            src = context_rows.index_select(0, pixel_index[sl])
            src.mul_(depth_flat.index_select(0, point_index[sl]).unsqueeze(1))
            out.index_add_(0, voxel_index[sl], src)
        ctx.save_for_backward(depth_flat, context_rows, point_index, pixel_index, voxel_index)
        ctx.chunk_size = chunk_size
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: Tensor):
        depth_flat, context_rows, point_index, pixel_index, voxel_index = ctx.saved_tensors
        need_depth, need_context = ctx.needs_input_grad[:2]
        grad_out = grad_out.contiguous()
        grad_depth = torch.zeros_like(depth_flat) if need_depth else None
        grad_context = torch.zeros_like(context_rows) if need_context else None
        for start in range(0, point_index.numel(), ctx.chunk_size):
            sl = slice(start, start + ctx.chunk_size)
            grad_rows = grad_out.index_select(0, voxel_index[sl])  # (m, C)
            if need_depth:
                # Each pseudo point appears once in the plan, so a plain scatter is exact.
                feats = context_rows.index_select(0, pixel_index[sl])
                grad_depth.index_copy_(0, point_index[sl], (grad_rows * feats).sum(dim=1))
            if need_context:
                grad_rows.mul_(depth_flat.index_select(0, point_index[sl]).unsqueeze(1))
                grad_context.index_add_(0, pixel_index[sl], grad_rows)
        return grad_depth, grad_context, None, None, None, None, None


def _pool_pytorch(depth: Tensor, context: Tensor, plan: LSSPoolingPlan, chunk_size: int) -> Tensor:
    """Reference implementation: ``depth (B, N, D, h, w)``, ``context (B, N, C, h, w)`` ->
    ``(B, C, X, Y, Z)`` in ``channels_last_3d`` memory (no copy after the accumulation)."""
    bsz, ncam, chans, h, w = context.shape
    nx, ny, nz = plan.grid_shape
    context_rows = context.permute(0, 1, 3, 4, 2).reshape(bsz * ncam * h * w, chans)
    out = _VoxelPoolFunction.apply(
        depth.reshape(-1),
        context_rows,
        plan.point_index,
        plan.pixel_index,
        plan.voxel_index,
        bsz * nx * ny * nz,
        chunk_size,
    )
    return out.view(bsz, nx, ny, nz, chans).permute(0, 4, 1, 2, 3)


# Name -> implementation; a fused kernel registers here with the same signature.
LSS_POOL_IMPLS = MappingProxyType({'pytorch': _pool_pytorch})


def lss_voxel_pool(
    depth: Tensor,
    context: Tensor,
    plan: LSSPoolingPlan,
    impl: str = 'pytorch',
    chunk_size: int = 65536,
) -> Tensor:
    """Sum the outer product ``context (x) depth`` of every kept pseudo point into its voxel.

    Args:
        depth: ``(B, N, D, h, w)`` depth weights (the depth head's probabilities).
        context: ``(B, N, C, h, w)`` context features.
        plan: indices from :func:`build_pooling_plan` for the same ``(B, N, D, h, w)``.
        impl: a key of ``LSS_POOL_IMPLS``.
        chunk_size: points per chunk (bounds the temporary ``(chunk_size, C)`` buffer).

    Returns:
        ``(B, C, X, Y, Z)``; voxels reached by no point are 0. Differentiable in ``depth`` and
        ``context``. Computed in the dtype of ``context`` (cast to float32 under autocast before
        calling, as the view transformer does: index_add_ in bf16 loses mass).
    """
    if impl not in LSS_POOL_IMPLS:
        raise ValueError(f'pool impl {impl!r} is unknown; available: {tuple(LSS_POOL_IMPLS)}')
    if depth.dim() != 5 or tuple(depth.shape) != tuple(plan.depth_shape):
        raise ValueError(
            f'depth has shape {tuple(depth.shape)}, the pooling plan was built for '
            f'(B, N, D, h, w) = {plan.depth_shape}'
        )
    bsz, ncam, _, h, w = plan.depth_shape
    if context.dim() != 5 or (context.shape[:2] + context.shape[3:]) != (bsz, ncam, h, w):
        raise ValueError(
            f'context must have shape (B, N, C, h, w) = ({bsz}, {ncam}, C, {h}, {w}), '
            f'got {tuple(context.shape)}'
        )
    if depth.dtype != context.dtype:
        raise ValueError(f'depth ({depth.dtype}) and context ({context.dtype}) dtypes differ')
    if chunk_size < 1:
        raise ValueError(f'chunk_size must be >= 1, got {chunk_size}')
    return LSS_POOL_IMPLS[impl](depth, context, plan, chunk_size)
