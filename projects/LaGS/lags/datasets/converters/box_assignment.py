"""Box-to-voxel instance assignment: the rule that turns Occ3D semantics into 4D panoptic labels.

The rule (docs/data.md), for every voxel of an Occ3D *thing* class c:

1. the id of the GT box of class c that contains the voxel centre;
2. several boxes of class c contain it: the box whose centre is nearest relative to its size
   (smallest ``|| local offset / half size ||_2``);
3. no box of class c contains it: the box of class c at the smallest point-to-box distance;
4. no box of class c in the frame at all: 0.

Written with numpy because we also need distances and size-normalised offsets, which the box
structures' containment ops (mmcv ``points_in_boxes_*``) do not give; the work is one (voxels x
boxes) broadcast per class, chunked over voxels, so a full Occ3D frame takes milliseconds.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def _box_local(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Offsets of ``points`` (N, 3) in each box's frame: (N, M, 3)."""
    d = points[:, None, :] - boxes[None, :, :3]
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    lx = c * d[..., 0] + s * d[..., 1]
    ly = -s * d[..., 0] + c * d[..., 1]
    return np.stack([lx, ly, d[..., 2]], axis=-1)


def _check_boxes(boxes: np.ndarray) -> np.ndarray:
    boxes = np.asarray(boxes, dtype=np.float64)
    if boxes.ndim != 2 or boxes.shape[1] < 7:
        raise ValueError(f'boxes must be (M, 7) [x, y, z, l, w, h, yaw], got shape {boxes.shape}')
    return boxes[:, :7]


def points_in_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Which points lie inside which boxes (faces included).

    Args:
        points: (N, 3) metres.
        boxes: (M, 7) [x, y, z, l, w, h, yaw], (x, y, z) the box centre (gravity centre), yaw about z.

    Returns:
        (N, M) bool.
    """
    boxes = _check_boxes(boxes)
    points = np.asarray(points, dtype=np.float64)[:, :3]
    local = _box_local(points, boxes)
    return np.all(np.abs(local) <= boxes[None, :, 3:6] / 2, axis=-1)


def point_box_distance(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Euclidean distance from each point to each box (0 inside): (N, M) float64 metres."""
    boxes = _check_boxes(boxes)
    points = np.asarray(points, dtype=np.float64)[:, :3]
    local = _box_local(points, boxes)
    out = np.maximum(np.abs(local) - boxes[None, :, 3:6] / 2, 0.0)
    return np.linalg.norm(out, axis=-1)


def assign_instance_ids(
    semantics: np.ndarray,
    boxes: np.ndarray,
    box_labels: np.ndarray,
    box_ids: np.ndarray,
    thing_classes: Sequence[int],
    grid_min: Sequence[float],
    voxel_size: Sequence[float],
    chunk_size: int = 65536,
) -> np.ndarray:
    """Give every thing voxel the id of a GT box of its class (the module's rule).

    Args:
        semantics: (X, Y, Z) integer classes.
        boxes: (M, 7) [x, y, z, l, w, h, yaw] in the grid's frame, (x, y, z) the gravity centre.
        box_labels: (M,) class of each box, in the class space of ``semantics``.
        box_ids: (M,) instance id of each box (> 0).
        thing_classes: classes that get instance ids.
        grid_min: (3,) metres of the grid corner; voxel centres are
            ``grid_min + (index + 0.5) * voxel_size``.
        voxel_size: (3,) metres.
        chunk_size: voxels per broadcast chunk (bounds memory to chunk_size x boxes-of-a-class).

    Returns:
        (X, Y, Z) int32 instance ids, 0 = no instance.
    """
    semantics = np.asarray(semantics)
    if semantics.ndim != 3:
        raise ValueError(f'semantics must be (X, Y, Z), got shape {semantics.shape}')
    boxes = _check_boxes(np.asarray(boxes, dtype=np.float64).reshape(-1, 7))
    box_labels = np.asarray(box_labels).reshape(-1)
    box_ids = np.asarray(box_ids).reshape(-1)
    if not len(boxes) == len(box_labels) == len(box_ids):
        raise ValueError(
            f'{len(boxes)} boxes, {len(box_labels)} labels and {len(box_ids)} ids differ in number'
        )
    if np.any(box_ids <= 0):
        raise ValueError(f'box ids must be > 0 (0 means no instance), got {box_ids[box_ids <= 0][:5]}')
    grid_min = np.asarray(grid_min, dtype=np.float64)
    voxel_size = np.asarray(voxel_size, dtype=np.float64)
    out = np.zeros(semantics.shape, dtype=np.int32)
    flat_sem = semantics.reshape(-1)
    flat_out = out.reshape(-1)
    for cls in thing_classes:
        vox = np.nonzero(flat_sem == cls)[0]
        sel = np.nonzero(box_labels == cls)[0]
        if vox.size == 0 or sel.size == 0:
            continue  # rule 4: no box of that class -> 0 (already)
        cb, half, ids = boxes[sel], boxes[sel, 3:6] / 2, box_ids[sel]
        for start in range(0, vox.size, chunk_size):
            v = vox[start : start + chunk_size]
            ijk = np.stack(np.unravel_index(v, semantics.shape), axis=1)
            centres = grid_min + (ijk + 0.5) * voxel_size
            local = _box_local(centres, cb)  # (n, m, 3)
            inside = np.all(np.abs(local) <= half, axis=-1)
            rel = np.linalg.norm(local / half, axis=-1)
            dist = np.linalg.norm(np.maximum(np.abs(local) - half, 0.0), axis=-1)
            # inside some box: size-relative centre distance among containing boxes (rules 1, 2);
            # else the plain point-to-box distance (rule 3)
            any_in = inside.any(axis=1)
            score = np.where(any_in[:, None], np.where(inside, rel, np.inf), dist)
            flat_out[v] = ids[np.argmin(score, axis=1)]
    return out
