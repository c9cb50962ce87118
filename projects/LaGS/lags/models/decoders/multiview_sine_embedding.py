"""Sine position embedding of multi-view image features over (camera, row, column), from the padding mask."""

from __future__ import annotations

import math

import torch
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor, nn


@MODELS.register_module()
class LaGSMultiViewSineEmbedding(BaseModule):
    """Embeds each valid feature cell by its normalised cumulative index along camera, row and column.

    For every axis the index of a cell is the count of valid (unpadded) cells up to it, divided by the
    axis total (+ ``eps``) and scaled by ``scale``; channel ``k`` of ``num_feats`` divides it by
    ``temperature ** (2 * (k // 2) / num_feats)``. Each axis gives a [sin of the even | cos of the odd
    channels] block; the blocks of (camera, row, column) are concatenated and passed through a
    1x1-conv MLP (``num_feats * 3 -> 4 C -> C``).

    Args:
        embed_dims: output channels C.
        num_feats: encoding channels per axis (even; released: 128).
        temperature: wavelength base.
        scale: range of the normalised index (2 pi).
        eps: added to the per-axis totals.
    """

    def __init__(
        self,
        embed_dims: int = 256,
        num_feats: int = 128,
        temperature: float = 10000.0,
        scale: float = 2 * math.pi,
        eps: float = 1e-6,
        init_cfg: dict | None = None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        if num_feats % 2:
            raise ValueError(f'num_feats must be even, got {num_feats}')
        self.embed_dims = embed_dims
        self.num_feats = num_feats
        self.temperature = temperature
        self.scale = scale
        self.eps = eps
        self.encoder = nn.Sequential(
            nn.Conv2d(num_feats * 3, embed_dims * 4, kernel_size=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(embed_dims * 4, embed_dims, kernel_size=1),
        )

    def encode(self, padding_mask: Tensor, dtype: torch.dtype = torch.float32) -> Tensor:
        """(B, N, H, W) bool (True: padded) -> (B, N, 3 * num_feats, H, W) sine encoding."""
        if padding_mask.dim() != 4:
            raise ValueError(f'padding_mask must be (B, N, H, W), got {tuple(padding_mask.shape)}')
        valid = (~padding_mask.bool()).to(dtype)
        k = torch.arange(self.num_feats, dtype=dtype, device=padding_mask.device)
        divisor = self.temperature ** (2 * torch.div(k, 2, rounding_mode='floor') / self.num_feats)
        blocks = []
        for axis in (1, 2, 3):  # camera, row, column
            idx = valid.cumsum(axis)
            total = idx.narrow(axis, idx.shape[axis] - 1, 1)
            angles = (idx / (total + self.eps) * self.scale)[..., None] / divisor
            blocks += [angles[..., 0::2].sin(), angles[..., 1::2].cos()]
        return torch.cat(blocks, -1).permute(0, 1, 4, 2, 3)

    def forward(self, padding_mask: Tensor) -> Tensor:
        """(B, N, H, W) bool padding mask -> (B, N, C, H, W) embedding."""
        bsz, ncam, h, w = padding_mask.shape
        dtype = self.encoder[0].weight.dtype
        enc = self.encode(padding_mask, dtype).flatten(0, 1)
        return self.encoder(enc).view(bsz, ncam, self.embed_dims, h, w)
