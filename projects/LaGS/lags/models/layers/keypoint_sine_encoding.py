"""Sine encoding of normalised 3D keypoints followed by a learned MLP (the released encoder's query
position embedding)."""

from __future__ import annotations

import math

import torch
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor, nn


def interleaved_sine_3d(
    coords: Tensor, num_feats: int = 128, temperature: float = 10000.0, scale: float = 2 * math.pi
) -> Tensor:
    """Per-axis sinusoidal features, sin/cos interleaved, axes concatenated as (y, x, z).

    Args:
        coords: (..., 3) points (x, y, z), normalised to [0, 1].
        num_feats: features per axis (even).
        temperature: frequency base.
        scale: factor applied to the coordinates before the frequencies.

    Returns:
        (..., 3 * num_feats): for each axis ``[sin f_0, cos f_1, sin f_2, cos f_3, ...]`` with
        ``f_i = coord * scale / temperature ** (2 * (i // 2) / num_feats)``; the y block comes first,
        then x, then z (the released model's layout).
    """
    if coords.shape[-1] != 3:
        raise ValueError(f'interleaved_sine_3d: coords must be (..., 3), got {tuple(coords.shape)}')
    if num_feats % 2:
        raise ValueError(f'interleaved_sine_3d: num_feats must be even, got {num_feats}')
    index = torch.arange(num_feats, dtype=coords.dtype, device=coords.device)
    divisor = temperature ** (2 * torch.div(index, 2, rounding_mode='floor') / num_feats)
    phases = (coords * scale).unsqueeze(-1) / divisor  # (..., 3, F)
    waves = torch.stack((phases[..., 0::2].sin(), phases[..., 1::2].cos()), dim=-1).flatten(-2)
    x_feats, y_feats, z_feats = waves.unbind(-2)
    return torch.cat((y_feats, x_feats, z_feats), dim=-1)


@MODELS.register_module()
class LaGSKeypointSineEncoding(BaseModule):
    """(B, P, 3) keypoints in [0, 1] -> (B, P, C) position embedding.

    :func:`interleaved_sine_3d` (``3 * num_feats`` channels), then Linear - ReLU - Linear to
    ``embed_dims`` (released: 128 features per axis, 384 -> 256 -> 256).

    Args:
        embed_dims (int): C.
        num_feats (int): sine features per axis.
        temperature (float): frequency base of the sine features.
    """

    def __init__(
        self, embed_dims: int = 256, num_feats: int = 128, temperature: float = 10000.0, init_cfg=None
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        self.num_feats = num_feats
        self.temperature = temperature
        self.mlp = nn.Sequential(
            nn.Linear(3 * num_feats, embed_dims), nn.ReLU(inplace=True), nn.Linear(embed_dims, embed_dims)
        )

    def forward(self, coords01: Tensor) -> Tensor:
        """coords01 (B, P, 3) in [0, 1] (x, y, z) -> (B, P, C)."""
        return self.mlp(interleaved_sine_3d(coords01, self.num_feats, self.temperature))
