"""Feature pyramid of the released LaGS models (1x1 laterals, nearest top-down sum, 3x3 outputs)."""

from __future__ import annotations

from collections.abc import Sequence

import torch.nn.functional as F
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor, nn


@MODELS.register_module()
class LaGSFPN(BaseModule):
    """FPN returning the levels ``out_levels`` of the fused pyramid, finest first.

    Inputs below ``min(out_levels)`` are dropped (no lateral conv). Every remaining input gets a 1x1
    lateral conv (with bias) to ``out_channels``; from the coarsest level down, each lateral gets
    the next coarser one added, resized with ``F.interpolate(size=..., mode=upsample_mode)``; every
    returned level then goes through its own 3x3 conv (with bias, padding 1). No norms, no
    activations, no extra levels.

    Released settings: V99 ``in_channels=[768, 1024]``, one output (stride 16); R50
    ``in_channels=[256, 512, 1024, 2048]``, four outputs (strides 4 ... 32).

    Args:
        in_channels: channels of each backbone level, finest first.
        out_channels: channels of every output level (256).
        num_outs: return the ``num_outs`` finest levels (``out_levels = range(num_outs)``).
        out_levels: the input levels to return (sorted, unique); instead of ``num_outs``.
        upsample_mode: ``F.interpolate`` mode of the top-down path (``'nearest'``).
        init_cfg: default Xavier-uniform convs with zero bias (the released initialisation).
    """

    def __init__(
        self,
        in_channels: Sequence[int],
        out_channels: int = 256,
        num_outs: int | None = None,
        out_levels: Sequence[int] | None = None,
        upsample_mode: str = 'nearest',
        init_cfg: dict | list | None = None,
    ) -> None:
        if init_cfg is None:
            init_cfg = dict(type='Xavier', layer='Conv2d', distribution='uniform', bias=0.0)
        super().__init__(init_cfg=init_cfg)
        in_channels = [int(c) for c in in_channels]
        if not in_channels:
            raise ValueError('LaGSFPN: in_channels is empty')
        if (num_outs is None) == (out_levels is None):
            raise ValueError('LaGSFPN: give exactly one of num_outs and out_levels')
        if out_levels is None:
            out_levels = list(range(int(num_outs)))
        out_levels = [int(i) for i in out_levels]
        if (
            not out_levels
            or out_levels != sorted(set(out_levels))
            or any(not 0 <= i < len(in_channels) for i in out_levels)
        ):
            raise ValueError(
                f'LaGSFPN: out_levels {out_levels} must be sorted, unique and within '
                f'0..{len(in_channels) - 1} ({len(in_channels)} inputs)'
            )
        self.in_channels = in_channels
        self.out_channels = int(out_channels)
        self.start_level = out_levels[0]
        self.out_levels = out_levels
        self.upsample_mode = upsample_mode
        self.lateral_convs = nn.ModuleList(
            nn.Conv2d(c, self.out_channels, 1) for c in in_channels[self.start_level :]
        )
        self.output_convs = nn.ModuleList(
            nn.Conv2d(self.out_channels, self.out_channels, 3, padding=1) for _ in out_levels
        )

    def forward(self, inputs: Sequence[Tensor]) -> tuple[Tensor, ...]:
        """``len(in_channels)`` maps ``(B, C_i, H_i, W_i)``, finest first -> one map
        ``(B, out_channels, H_l, W_l)`` per level ``l`` of ``out_levels``."""
        if len(inputs) != len(self.in_channels):
            raise ValueError(f'LaGSFPN expects {len(self.in_channels)} inputs, got {len(inputs)}')
        laterals = [conv(x) for conv, x in zip(self.lateral_convs, inputs[self.start_level :])]
        for i in range(len(laterals) - 1, 0, -1):
            coarse = F.interpolate(laterals[i], size=laterals[i - 1].shape[-2:], mode=self.upsample_mode)
            laterals[i - 1] = laterals[i - 1] + coarse
        return tuple(
            conv(laterals[level - self.start_level])
            for conv, level in zip(self.output_convs, self.out_levels)
        )
