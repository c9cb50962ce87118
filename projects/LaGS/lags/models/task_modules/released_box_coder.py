"""The released LaGS / PF-Track 10-value box code: the one owner of its layout and its box range.

The released heads (the dual-stream tracking head, the ST-Refiner) regress DETR3D's code
``[x, y, log w, log l, z, log h, sin r, cos r, vx, vy]``: the centre sits in entries 0, 1 and 4, the
sizes are (width, length, height) and ``r`` is the yaw in the pre-1.0 mmdet3d LiDAR convention,
``r = -yaw - pi / 2`` with ``yaw`` this package's heading (mmdet3d >= 1.0, nuScenes). This package's
own code (:mod:`.box_coder_3d`) is ``[x, y, z, log l, log w, log h, sin yaw, cos yaw, vx, vy]``;
metric boxes are ``[x, y, z, l, w, h, yaw, vx, vy]``.

The centre entries are offsets in logit space from a reference point normalised to [0, 1] over the
*box range* (the release's ``pc_range``, [-51.2, -51.2, -1, 51.2, 51.2, 5.4] m in its configs); the
range is configuration (``model.box_range``, handed to every module that uses the code as its
``pc_range``), never a default here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from mmdet.models.layers import inverse_sigmoid
from torch import Tensor

RELEASED_CODE_SIZE = 10
#: Entries of the released code holding x, y, z.
RELEASED_CENTRE_DIMS = (0, 1, 4)
#: Index into the released code [x, y, log w, log l, z, log h, sin, cos, vx, vy] of each entry of this
#: package's code [x, y, z, log l, log w, log h, sin, cos, vx, vy] (the yaw convention is not converted).
RELEASED_TO_BOX_CODE = (0, 1, 4, 3, 2, 5, 6, 7, 8, 9)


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


def released_code_to_box_code(code: Tensor) -> Tensor:
    """(..., 10) released codes -> (..., 10) this package's codes, entries reordered only."""
    if code.shape[-1] != RELEASED_CODE_SIZE:
        raise ValueError(f'released box codes need {RELEASED_CODE_SIZE} values, got {tuple(code.shape)}')
    return code[..., list(RELEASED_TO_BOX_CODE)]


class ReleasedBoxCoder:
    """The released code's reference-point refinement over a box range.

    Args:
        box_range: [x0, y0, z0, x1, y1, z1] metres (the release's ``pc_range``); reference points are
            normalised to [0, 1] over it.
    """

    code_size = RELEASED_CODE_SIZE
    centre_dims = RELEASED_CENTRE_DIMS

    def __init__(self, box_range: Sequence[float]) -> None:
        box_range = tuple(float(v) for v in box_range)
        if len(box_range) != 6 or any(lo >= hi for lo, hi in zip(box_range[:3], box_range[3:])):
            raise ValueError(
                f'box_range (pc_range) must be [x0, y0, z0, x1, y1, z1] metres with x0 < x1 ..., got '
                f'{list(box_range)}'
            )
        self.box_range = box_range

    def bounds(self, like: Tensor) -> tuple[Tensor, Tensor]:
        """Corner (3,) and extent (3,) of the box range in metres, in ``like``'s dtype and device (a
        float64 run must not see float32-rounded bounds)."""
        rng = torch.tensor(self.box_range, dtype=like.dtype, device=like.device)
        return rng[:3], rng[3:] - rng[:3]

    def normalise(self, points: Tensor) -> Tensor:
        """(..., 3) metres -> (..., 3) in [0, 1] over the box range (not clamped)."""
        lo, size = self.bounds(points)
        return (points - lo) / size

    def denormalise(self, points01: Tensor) -> Tensor:
        """(..., 3) in [0, 1] over the box range -> (..., 3) metres."""
        lo, size = self.bounds(points01)
        return points01 * size + lo

    def refine_centre(self, code: Tensor, ref01: Tensor, eps: float = 1e-5) -> tuple[Tensor, Tensor]:
        """The released heads' box refinement: ``sigmoid(delta + logit(ref))`` on the centre entries.

        Args:
            code: (..., 10) raw regressed codes; the centre entries are logit-space offsets.
            ref01: (..., 3) reference points in [0, 1] over the box range (broadcast against
                ``code[..., centre]``).
            eps: clamp of the reference-point logit.

        Returns:
            ``(refined, centre01)``: the codes with the centre entries in metres, and the refined
            centres (..., 3) in [0, 1] over the box range (the next reference points).
        """
        if code.shape[-1] != RELEASED_CODE_SIZE:
            raise ValueError(f'released box codes need {RELEASED_CODE_SIZE} values, got {tuple(code.shape)}')
        dims = list(RELEASED_CENTRE_DIMS)
        centre01 = (code[..., dims] + inverse_sigmoid(ref01, eps)).sigmoid()
        refined = code.clone()
        refined[..., dims] = self.denormalise(centre01)
        return refined, centre01
