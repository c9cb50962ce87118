"""4D-LCA-style association by voxel IoU (the paper's "4D-LCA" baseline), written from its description.

Each instance of frame t is compared with the instances of frame t-1 only: the previous voxels are
moved into the current grid frame by the ego motion (``inv(cur2global) @ prev2global``), re-voxelised,
and intersected with the current masks. Pairs of the same class with IoU >= ``iou_thr`` are matched by
the Hungarian algorithm (maximum total IoU); the others start new tracks. An instance missing for
one frame therefore loses its id (no prediction bridges the gap).
"""

from __future__ import annotations

import numpy as np
from mmdet3d.registry import MODELS

from .base import AssocFrame, LaGSAssociator, match, transform, voxel_centres


def warp_masks(masks: np.ndarray, grid, prev2cur: np.ndarray) -> np.ndarray:
    """Moves (K, X, Y, Z) bool masks by a rigid (4, 4) transform and re-voxelises them.

    Every occupied voxel centre is transformed and falls into the voxel that contains it; those
    leaving the grid are dropped. Returns (K, X, Y, Z) bool.
    """
    out = np.zeros_like(masks, dtype=bool)
    if not masks.any():
        return out
    k, *index = np.nonzero(masks)
    points = transform(voxel_centres(grid, np.stack(index, 1)), prev2cur)
    lo, size = np.asarray(grid.min), np.asarray(grid.voxel_size)
    new = np.floor((points - lo) / size).astype(np.int64)
    inside = ((new >= 0) & (new < np.asarray(grid.shape))).all(1)
    out[k[inside], new[inside, 0], new[inside, 1], new[inside, 2]] = True
    return out


def mask_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, X, Y, Z), (M, X, Y, Z) bool masks -> (N, M) voxel IoU (0 where the union is empty)."""
    fa = a.reshape(len(a), -1).astype(np.float32)
    fb = b.reshape(len(b), -1).astype(np.float32)
    inter = fa @ fb.T
    union = fa.sum(1)[:, None] + fb.sum(1)[None] - inter
    return np.where(union > 0, inter / np.maximum(union, 1.0), 0.0)


@MODELS.register_module()
class LaGSLCAAssociator(LaGSAssociator):
    """Voxel-IoU matching with the previous frame after ego-motion compensation, same class only.

    Args:
        grid: the voxel grid.
        iou_thr: minimum IoU of a match (4D-LCA: 0.1).
        compensate_ego_motion: False compares the raw grids (an ablation).
    """

    compensates_ego_motion = True

    def __init__(self, grid, iou_thr: float = 0.1, compensate_ego_motion: bool = True) -> None:
        if not 0.0 < iou_thr <= 1.0:
            raise ValueError(f'LaGSLCAAssociator: iou_thr must be in (0, 1], got {iou_thr}')
        self.iou_thr, self.compensate = float(iou_thr), bool(compensate_ego_motion)
        self.compensates_ego_motion = self.compensate
        super().__init__(grid)

    state_attrs = (*LaGSAssociator.state_attrs, 'prev')

    def reset(self) -> None:
        self.prev = None  # (masks, labels, ids, pose) of the previous frame

    def _associate(self, frame: AssocFrame) -> np.ndarray:
        ids = np.zeros(len(frame), dtype=np.int64)
        if self.prev is not None and len(frame) and len(self.prev[0]):
            masks, labels, prev_ids, pose = self.prev
            if self.compensate:
                masks = warp_masks(masks, self.grid, np.linalg.solve(frame.pose, pose))
            iou = mask_iou(frame.masks, masks)
            ok = (iou >= self.iou_thr) & (frame.labels[:, None] == labels[None])
            for r, c in match(-iou, ok):
                ids[r] = prev_ids[c]
        for r in np.nonzero(ids == 0)[0]:
            ids[r] = self.new_id()
        self.prev = (frame.masks, frame.labels, ids.copy(), frame.pose)
        return ids
