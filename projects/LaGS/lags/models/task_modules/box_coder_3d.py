"""This package's box code: the decoder's box outputs and targets, the refiner loss (decoder stage
14). The released heads' code is :mod:`.released_box_coder`."""

from __future__ import annotations

import torch
from torch import Tensor

BOX_CODE_SIZE = 10  # x, y, z, log l, log w, log h, sin yaw, cos yaw, vx, vy


def encode_boxes_3d(boxes: Tensor, min_size: float = 1e-3) -> Tensor:
    """Encodes metric boxes into the regression space of the decoder.

    Args:
        boxes: (M, 9) [x, y, z, l, w, h, yaw, vx, vy]: gravity centre in metres, sizes in metres, yaw
            in radians, velocity in m/s.
        min_size: sizes are clamped to at least this (metres) before the log.

    Returns:
        (M, 10) [x, y, z, log l, log w, log h, sin yaw, cos yaw, vx, vy].
    """
    if boxes.dim() != 2 or boxes.shape[1] != 9:
        raise ValueError(f'boxes must be (M, 9) [x, y, z, l, w, h, yaw, vx, vy], got {tuple(boxes.shape)}')
    yaw = boxes[:, 6:7]
    return torch.cat(
        [boxes[:, :3], boxes[:, 3:6].clamp(min=min_size).log(), yaw.sin(), yaw.cos(), boxes[:, 7:9]], dim=1
    )


def decode_boxes_3d(codes: Tensor) -> Tensor:
    """Inverse of :func:`encode_boxes_3d`.

    Args:
        codes: (..., 10) [x, y, z, log l, log w, log h, sin yaw, cos yaw, vx, vy].

    Returns:
        (..., 9) [x, y, z, l, w, h, yaw, vx, vy] (yaw = atan2(sin, cos) in (-pi, pi]).
    """
    if codes.shape[-1] != BOX_CODE_SIZE:
        raise ValueError(
            f'box codes must have {BOX_CODE_SIZE} values in the last axis, got {tuple(codes.shape)}'
        )
    yaw = torch.atan2(codes[..., 6:7], codes[..., 7:8])
    return torch.cat([codes[..., :3], codes[..., 3:6].exp(), yaw, codes[..., 8:10]], dim=-1)
