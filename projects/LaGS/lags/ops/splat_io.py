"""What every engine of ``gaussian_splat`` takes and returns once the footprints are known.

:func:`lags.ops.gaussian_splat.splat_with_footprints` bundles its arguments into a
:class:`SplatInputs` and hands it to the chosen engine (the chunked PyTorch / fused CPU path's
``build_plan`` or the Triton engine's ``splat_triton``); both autograd Functions turn their
voxel-major sums into the op's volumes with :func:`voxel_volumes`. So the argument list, the
flattening over (B, G) and the output layout exist once.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor


class SplatInputs(NamedTuple):
    """The per-Gaussian terms and footprint boxes of a splat, and the grid they land in.

    Attributes:
        means: (B, G, 3) centres in metres, the compute dtype (float32 / float64).
        precision: (B, G, 3, 3) Sigma^-1 in m^-2.
        weight_scale: (B, G) ``alpha (2 pi)^(-3/2) / (s_x s_y s_z)`` in m^-3.
        features: (B, G, C) embeddings.
        lo: (B, G, 3) int64 first voxel index of each footprint box (clipped to the grid).
        size: (B, G, 3) int64 voxels per axis of each box (0 where the box misses the grid).
        grid_min: (3,) metres, the grid's lower corner.
        voxel_size: (3,) metres.
        grid_shape: (X, Y, Z) voxels per axis.
        cutoff: Mahalanobis radius applied inside the boxes, or None (every box voxel counts).
    """

    means: Tensor
    precision: Tensor
    weight_scale: Tensor
    features: Tensor
    lo: Tensor
    size: Tensor
    grid_min: Tensor
    voxel_size: Tensor
    grid_shape: tuple[int, int, int]
    cutoff: float | None

    def flat_gaussians(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The Gaussians flattened over (B, G), contiguous, as the autograd Functions take them:
        means (N, 3), precision (N, 3, 3), weight_scale (N,), features (N, C) with N = B G."""
        bsz, num, channels = self.features.shape
        return (
            self.means.reshape(bsz * num, 3).contiguous(),
            self.precision.reshape(bsz * num, 3, 3).contiguous(),
            self.weight_scale.reshape(bsz * num).contiguous(),
            self.features.reshape(bsz * num, channels).contiguous(),
        )


def voxel_volumes(
    ctx: torch.autograd.function.FunctionCtx,
    batch_size: int,
    grid_shape: tuple[int, int, int],
    occ: Tensor,
    feat: Tensor,
    density: Tensor,
    denom: Tensor,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """An engine's voxel-major forward sums (V = B X Y Z) -> the op's outputs.

    Args:
        ctx: the autograd Function's context (density and weight sum are marked non-differentiable).
        occ, density, denom: (V,); feat: (V, C).

    Returns:
        occ (B, X, Y, Z); feat (B, C, X, Y, Z) as a view of the voxel-major buffer, i.e.
        ``torch.channels_last_3d`` memory (a transpose copy would cost more than the splat's feature
        work); density and weight sum (a copy of ``denom``) (B, X, Y, Z).
    """
    volume = (batch_size, *grid_shape)
    occ = occ.view(volume)
    feat = feat.view(*volume, feat.shape[-1]).permute(0, 4, 1, 2, 3)
    density, weight_sum = density.view(volume), denom.clone().view(volume)
    ctx.mark_non_differentiable(density, weight_sum)
    return occ, feat, density, weight_sum
