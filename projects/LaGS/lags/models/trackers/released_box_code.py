"""The released LaGS / PF-Track 10-value box code and its relation to this package's metric boxes.

The released heads regress DETR3D's code ``[x, y, log w, log l, z, log h, sin r, cos r, vx, vy]``:
the centre sits in entries 0, 1 and 4, the sizes are (width, length, height) and ``r`` is the yaw in
the pre-1.0 mmdet3d LiDAR convention, ``r = -yaw - pi / 2`` with ``yaw`` this package's heading
(mmdet3d >= 1.0, nuScenes). Ours (:mod:`..task_modules.box_coder_3d`) is
``[x, y, z, log l, log w, log h, sin yaw, cos yaw, vx, vy]``; boxes are
``[x, y, z, l, w, h, yaw, vx, vy]``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

RELEASED_CODE_SIZE = 10
#: Entries of the released code holding x, y, z.
RELEASED_CENTRE_DIMS = (0, 1, 4)


def _wrap(angle: Tensor) -> Tensor:
    """Angle wrapped to [-pi, pi)."""
    return torch.remainder(angle + math.pi, 2.0 * math.pi) - math.pi


def released_code_to_boxes(code: Tensor) -> Tensor:
    """(..., 10) released box codes (centre in metres) -> (..., 9) ``[x, y, z, l, w, h, yaw, vx, vy]``."""
    if code.shape[-1] != RELEASED_CODE_SIZE:
        raise ValueError(f'released box codes need {RELEASED_CODE_SIZE} values, got {tuple(code.shape)}')
    x, y, log_w, log_l, z, log_h, sin_r, cos_r, vx, vy = code.unbind(-1)
    yaw = _wrap(-torch.atan2(sin_r, cos_r) - math.pi / 2)
    return torch.stack([x, y, z, log_l.exp(), log_w.exp(), log_h.exp(), yaw, vx, vy], -1)


def boxes_to_released_code(boxes: Tensor, min_size: float = 1e-3) -> Tensor:
    """Inverse of :func:`released_code_to_boxes`; sizes clamped to at least ``min_size`` metres."""
    if boxes.shape[-1] != 9:
        raise ValueError(f'boxes need 9 values [x, y, z, l, w, h, yaw, vx, vy], got {tuple(boxes.shape)}')
    x, y, z, length, width, height, yaw, vx, vy = boxes.unbind(-1)
    r = -yaw - math.pi / 2
    logs = [v.clamp(min=min_size).log() for v in (width, length, height)]
    return torch.stack([x, y, logs[0], logs[1], z, logs[2], r.sin(), r.cos(), vx, vy], -1)
