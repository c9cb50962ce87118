"""Sine encoding of the multi-camera feature-map grid (cumulative index over cameras, rows, columns)
followed by a 1x1-conv MLP."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor, nn


def image_padding_mask(
    feat_hw: Sequence[int], img_hw: Sequence[int], padding_lrtb: Sequence[int], device=None
) -> Tensor:
    """(h, w) bool mask, True where the feature cell lies in the image's padding.

    The pixel mask (1 in the padding ``left, right, top, bottom`` of an ``img_hw`` image) is resized
    to the feature grid by nearest-neighbour interpolation.
    """
    img_h, img_w = (int(v) for v in img_hw)
    left, right, top, bottom = (int(v) for v in padding_lrtb)
    mask = torch.ones((1, 1, img_h, img_w), dtype=torch.uint8, device=device)
    mask[..., top : img_h - bottom, left : img_w - right] = 0
    return F.interpolate(mask, size=tuple(int(v) for v in feat_hw), mode='nearest')[0, 0].bool()


@MODELS.register_module()
class LaGSMultiViewSineEncoding(BaseModule):
    """Padding mask (B, N, h, w) -> position embedding (B, N, C, h, w).

    The valid cells are counted cumulatively along the cameras, the rows and the columns; each count
    is divided by its last value (+ ``eps``) and multiplied by ``scale``. Per axis the
    ``num_feats`` frequencies ``T ** (2 * (i // 2) / num_feats)`` give a block of sines of the even
    ones followed by a block of cosines of the odd ones; the axes are concatenated as (camera, row,
    column) (``3 * num_feats`` channels), then 1x1 conv - ReLU - 1x1 conv (released: 384 -> 1024 ->
    256).

    Args:
        embed_dims (int): C.
        num_feats (int): features per axis.
        hidden_dims (int): width of the MLP.
        temperature (float): frequency base.
        normalize (bool): normalise the counts to (0, scale].
        scale (float): range of the normalised counts.
        eps (float): added to the last count before the division.
    """

    def __init__(
        self,
        embed_dims: int = 256,
        num_feats: int = 128,
        hidden_dims: int = 1024,
        temperature: float = 10000.0,
        normalize: bool = True,
        scale: float = 2 * math.pi,
        eps: float = 1e-6,
        init_cfg=None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        self.embed_dims = embed_dims
        self.num_feats = num_feats
        self.temperature = temperature
        self.normalize = normalize
        self.scale = scale
        self.eps = eps
        self.mlp = nn.Sequential(
            nn.Conv2d(3 * num_feats, hidden_dims, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(hidden_dims, embed_dims, 1),
        )

    def sine_features(self, padding_mask: Tensor, dtype: torch.dtype = torch.float32) -> Tensor:
        """(B, N, h, w) bool -> (B, N, 3 * num_feats, h, w) raw sine features."""
        if padding_mask.dim() != 4:
            raise ValueError(
                'LaGSMultiViewSineEncoding: padding_mask must be (B, N, h, w), got '
                f'{tuple(padding_mask.shape)}'
            )
        valid = (~padding_mask.bool()).to(dtype)
        index = torch.arange(self.num_feats, dtype=dtype, device=valid.device)
        divisor = self.temperature ** (2 * torch.div(index, 2, rounding_mode='floor') / self.num_feats)
        blocks = []
        for dim in (1, 2, 3):
            count = valid.cumsum(dim)
            if self.normalize:
                last = count.narrow(dim, count.shape[dim] - 1, 1)
                count = count / (last + self.eps) * self.scale
            phases = count.unsqueeze(-1) / divisor
            blocks += [phases[..., 0::2].sin(), phases[..., 1::2].cos()]
        return torch.cat(blocks, dim=-1).permute(0, 1, 4, 2, 3)

    def forward(self, padding_mask: Tensor, dtype: torch.dtype = torch.float32) -> Tensor:
        """padding_mask (B, N, h, w) bool (True = padding) -> (B, N, C, h, w) in ``dtype``."""
        feats = self.sine_features(padding_mask, dtype)
        bsz, cams = feats.shape[:2]
        out = self.mlp(feats.flatten(0, 1))
        return out.view(bsz, cams, self.embed_dims, *out.shape[-2:])
