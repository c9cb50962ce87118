"""Per-brick Gaussian lists of the Triton splat, built with torch ops on the tensors' device.

The grid (X, Y, Z) of every batch element is cut into bricks of ``brick`` voxels (the last bricks of
an axis may stick out of the grid; their outside voxels are masked in the kernels). A Gaussian is
listed in every brick its footprint box (:func:`lags.ops.gaussian_splat.cube_footprint`) touches:
the (Gaussian, brick) pairs are expanded with ``repeat_interleave``, sorted by brick (stable, so
within a brick the Gaussians keep their order and the forward is deterministic) and indexed by CSR
offsets. Bricks are launched busiest first (longest-processing-time order), so the few crowded
bricks do not end up as a tail after all the empty ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

#: Voxels per brick along (x, y, z): 256 voxels, one per lane of a 4-warp program (8 x 8 in the
#: ground plane, 4 in height, which has the fewest voxels in the Occ3D grids: 16).
BRICK_SHAPE = (8, 8, 4)


@dataclass
class BrickPlan:
    """Which Gaussians each brick walks (integer bookkeeping, no gradients).

    ``offsets[k]:offsets[k + 1]`` slices ``members`` (flat Gaussian indices ``b * G + i``) for brick
    ``k = b * NB + (bx * NBY + by) * NBZ + bz``; ``order`` lists the bricks in launch order.
    """

    offsets: Tensor  # (B * NB + 1,) int32
    members: Tensor  # (P,) int32, P (Gaussian, brick) pairs
    order: Tensor  # (B * NB,) int32
    bricks_per_axis: tuple[int, int, int]  # (NBX, NBY, NBZ)
    brick: tuple[int, int, int]
    batch_size: int
    grid_shape: tuple[int, int, int]

    @property
    def num_bricks(self) -> int:
        nbx, nby, nbz = self.bricks_per_axis
        return self.batch_size * nbx * nby * nbz


def build_brick_plan(
    lo: Tensor,
    size: Tensor,
    batch_size: int,
    grid_shape: tuple[int, int, int],
    brick: tuple[int, int, int] = BRICK_SHAPE,
) -> BrickPlan:
    """Lists every Gaussian in the bricks its box touches.

    Args:
        lo, size: (B, G, 3) int64 footprint boxes (first voxel, voxels per axis; 0 = misses the grid).
        batch_size: B. grid_shape: (X, Y, Z). brick: voxels per brick along each axis, powers of two.
    """
    if any(n < 1 or n & (n - 1) for n in brick):
        raise ValueError(f'gaussian_splat (triton): brick sides must be powers of two, got {brick!r}')
    device = lo.device
    lo, size = lo.reshape(-1, 3), size.reshape(-1, 3)
    num = lo.shape[0] // max(batch_size, 1)
    side = torch.tensor(brick, device=device)
    per_axis = tuple(-(-n // b) for n, b in zip(grid_shape, brick))
    nbx, nby, nbz = per_axis
    first = torch.div(lo, side, rounding_mode='floor')
    last = torch.div(lo + size - 1, side, rounding_mode='floor')
    nonempty = (size > 0).all(1, keepdim=True)
    extent = torch.where(nonempty, last - first + 1, torch.zeros_like(first))
    count = extent.prod(1)
    total = int(count.sum())  # the one host synchronisation of the plan
    owner = torch.repeat_interleave(torch.arange(count.numel(), device=device), count, output_size=total)
    rank = torch.arange(total, device=device) - (torch.cumsum(count, 0) - count)[owner]
    ext = extent[owner]
    bz = rank % ext[:, 2]
    by = torch.div(rank, ext[:, 2], rounding_mode='floor') % ext[:, 1]
    bx = torch.div(rank, ext[:, 1] * ext[:, 2], rounding_mode='floor')
    corner = first[owner]
    batch = torch.div(owner, max(num, 1), rounding_mode='floor')
    key = (
        batch * (nbx * nby * nbz) + ((corner[:, 0] + bx) * nby + corner[:, 1] + by) * nbz + corner[:, 2] + bz
    )
    key, perm = torch.sort(key, stable=True)
    num_bricks = batch_size * nbx * nby * nbz
    per_brick = torch.bincount(key, minlength=num_bricks)
    offsets = torch.zeros(num_bricks + 1, dtype=torch.int64, device=device)
    torch.cumsum(per_brick, 0, out=offsets[1:])
    order = torch.argsort(per_brick, descending=True, stable=True)
    return BrickPlan(
        offsets=offsets.to(torch.int32),
        members=owner[perm].to(torch.int32),
        order=order.to(torch.int32),
        bricks_per_axis=per_axis,
        brick=tuple(brick),
        batch_size=batch_size,
        grid_shape=tuple(grid_shape),
    )
