"""Hand-made sequences on a tiny grid: 16 x 16 x 4 voxels of 1 m, centred on the grid-frame origin."""

from __future__ import annotations

import numpy as np

from lags.models.trackers.associators import AssocFrame

GRID = dict(range=[-8.0, -8.0, 0.0, 8.0, 8.0, 4.0], voxel_size=[1.0, 1.0, 1.0], frame='ego')
SHAPE = (16, 16, 4)
CAR, PEDESTRIAN = 4, 7


def box_mask(x0: int, x1: int, y0: int, y1: int, z0: int = 0, z1: int = 2) -> np.ndarray:
    """(X, Y, Z) bool mask of the voxel block [x0, x1) x [y0, y1) x [z0, z1)."""
    mask = np.zeros(SHAPE, bool)
    mask[x0:x1, y0:y1, z0:z1] = True
    return mask


def pose(tx: float = 0.0, ty: float = 0.0, quarter_turns: int = 0) -> np.ndarray:
    """(4, 4) grid-to-global pose: a rotation by quarter turns about z, then a translation (m)."""
    c, s = np.round(np.cos(quarter_turns * np.pi / 2)), np.round(np.sin(quarter_turns * np.pi / 2))
    out = np.eye(4)
    out[:2, :2] = [[c, -s], [s, c]]
    out[:2, 3] = [tx, ty]
    return out


def frame(masks, labels, pose_, start=False, embeddings=None) -> AssocFrame:
    masks = np.stack(masks) if len(masks) else np.zeros((0, *SHAPE), bool)
    return AssocFrame(
        masks=masks, labels=np.asarray(labels), pose=pose_, sequence_start=start, embeddings=embeddings
    )


def global_block_mask(points: np.ndarray, grid_pose: np.ndarray) -> np.ndarray:
    """The grid mask of static global points (N, 3) (voxel centres) seen from ``grid_pose``."""
    local = (points - grid_pose[:3, 3]) @ grid_pose[:3, :3]
    index = np.floor(local - np.array(GRID['range'][:3])).astype(int)
    mask = np.zeros(SHAPE, bool)
    inside = ((index >= 0) & (index < np.array(SHAPE))).all(1)
    mask[tuple(index[inside].T)] = True
    return mask
