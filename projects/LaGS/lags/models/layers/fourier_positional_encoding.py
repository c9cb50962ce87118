"""Fourier-feature positional encoding of 3D coordinates (stage 9 of the architecture)."""

import math
from collections.abc import Mapping

import torch
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor, nn

from ...structures import GridSpec


def fourier_features(coords01: Tensor, num_frequencies: int) -> Tensor:
    """Sinusoidal features of normalised coordinates.

    For every axis a and frequency index k in [0, num_frequencies) the features are
    ``sin(2 pi 2**k x_a)`` and ``cos(2 pi 2**k x_a)``, laid out as ``[sin (3 * F), cos (3 * F)]``
    with the axis varying fastest inside each frequency block.

    Args:
        coords01 (Tensor): (..., 3) coordinates normalised to [0, 1] over the grid range.
        num_frequencies (int): F, the number of octaves.

    Returns:
        Tensor: (..., 6 * F) features.
    """
    freqs = 2.0 ** torch.arange(num_frequencies, dtype=coords01.dtype, device=coords01.device)
    # (..., F, 3): frequency-major so a block of 3 holds one octave of x, y, z.
    angles = 2.0 * math.pi * coords01.unsqueeze(-2) * freqs.unsqueeze(-1)
    angles = angles.flatten(-2)
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


@MODELS.register_module()
class LaGSFourierPositionalEncoding(BaseModule):
    """Fourier features of metric coordinates followed by a 2-layer MLP to ``embed_dims``.

    The encoder adds the result to queries and keys (never values) of every attention, so relations
    between points are learned from their positions instead of fixed neighbourhoods.

    Args:
        embed_dims (int): C, output channels.
        num_frequencies (int): F octaves per axis; 8 reaches a period of 80 m / 2**7 = 0.625 m in x.
        grid (GridSpec | Mapping): the voxel grid (``GridSpec`` or its config dict); coordinates
            are normalised to [0, 1] over its range.
    """

    def __init__(
        self,
        grid: GridSpec | Mapping,
        embed_dims: int = 256,
        num_frequencies: int = 8,
        init_cfg: dict | None = None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        if num_frequencies < 1:
            raise ValueError(f'num_frequencies must be >= 1, got {num_frequencies}')
        self.grid = GridSpec.coerce(grid)
        self.num_frequencies = num_frequencies
        self.mlp = nn.Sequential(
            nn.Linear(6 * num_frequencies, embed_dims),
            nn.ReLU(inplace=True),
            nn.Linear(embed_dims, embed_dims),
        )

    def normalise(self, coords: Tensor) -> Tensor:
        """(..., 3) metres -> (..., 3) in [0, 1] over the grid range (not clamped).

        The range is taken in float32 and then cast to ``coords``' dtype (not computed in that
        dtype), so a float64 or bf16 input sees the same corner and extent as the float32 model.
        """
        lo = self.grid.min_tensor(coords.device, torch.float32).to(coords)
        return (coords - lo) / self.grid.size_tensor(coords.device, torch.float32).to(coords)

    def forward(self, coords: Tensor) -> Tensor:
        """Encode coordinates.

        Args:
            coords (Tensor): (B, P, 3) metres in the ego frame.

        Returns:
            Tensor: (B, P, C) positional embedding.
        """
        if coords.shape[-1] != 3:
            raise ValueError(f'coords must end in 3 (x, y, z), got shape {tuple(coords.shape)}')
        feats = fourier_features(self.normalise(coords), self.num_frequencies)
        return self.mlp(feats.to(self.mlp[0].weight.dtype))
