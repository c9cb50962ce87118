"""Ego-motion compensation of track positions between consecutive frames (stage 15).

mmdet3d's box structures rotate boxes about the origin of one frame, but moving points between two
poses given as 4x4 sensor-to-global matrices is not among their operations; these few lines do it.
The release (PF-Track's ``update_ego``) moves only points: reference points, history and future
points, and box centres with them; headings, velocities and predicted motion steps are not rotated.

All poses are ``frame2global`` matrices (4, 4) of the frame the points are expressed in: pass
``ego2global`` when queries live in the ego frame, ``ego2global @ lidar2ego`` for the LiDAR frame.
"""

from __future__ import annotations

import torch
from torch import Tensor


def _check_pose(name: str, pose: Tensor) -> None:
    if pose.shape != (4, 4):
        raise ValueError(f'{name} must be a (4, 4) frame-to-global matrix, got shape {tuple(pose.shape)}')
    if not torch.isfinite(pose).all():
        raise ValueError(f'{name} has non-finite entries: {pose.tolist()}')


def relative_pose(prev2global: Tensor, cur2global: Tensor) -> Tensor:
    """The transform from the previous frame into the current one, ``inv(cur2global) @ prev2global``.

    Args:
        prev2global: (4, 4) pose of the previous frame.
        cur2global: (4, 4) pose of the current frame.

    Returns:
        (4, 4) float64 ``prev -> cur`` matrix (global translations of kilometres lose centimetres in
        float32, hence float64).
    """
    _check_pose('prev2global', prev2global)
    _check_pose('cur2global', cur2global)
    return torch.linalg.solve(cur2global.double(), prev2global.double())


def transform_points(points: Tensor, pose: Tensor) -> Tensor:
    """Applies a rigid (4, 4) transform to points (..., 3) in metres; keeps their dtype."""
    if points.shape[-1] != 3:
        raise ValueError(f'points must be (..., 3), got {tuple(points.shape)}')
    _check_pose('pose', pose)
    pose = pose.to(points.dtype)
    return points @ pose[:3, :3].T + pose[:3, 3]
