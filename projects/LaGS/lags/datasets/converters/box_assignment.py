"""Box-to-voxel instance assignment: the rule that turns Occ3D semantics into 4D panoptic labels.

The rule is the authors' release (``occupancy.BuildInstanceLabels`` at evaluation and in training,
docs/data.md). For every voxel whose semantic class c is a thing class, only the GT boxes of class c
are considered:

1. no box of class c in the frame: no instance;
2. exactly one box of class c overlaps the voxel **cube** (a closed separating-axis test of the
   rotated box against the voxel's axis-aligned cube: any overlap counts, touching included; not
   "voxel centre inside the box"): that box;
3. several boxes of class c overlap it: the box of class c (over **all** boxes of the class, also
   those that do not overlap the voxel) with the smallest extent-scaled distance of the voxel
   centre, ``|| max(|local| - half size, 0) * size ||_2`` (the release's distance to the box planes
   along unnormalised face normals: the metric distance along each box axis times the box's extent
   on that axis, 0 inside; a centre inside a box therefore wins, and between boxes the narrower box
   is favoured);
4. no box of class c overlaps it: the box of class c at the smallest metric distance of the voxel
   centre to the box, if that distance is ``<= max_distance`` (the release's 100 m);
5. otherwise: no instance.

Ties go to the first box of the class in annotation order. Boxes are yaw-only (rotated about z),
for which the five axes x, y, z, and the box's two horizontal axes separate exactly.

Box format: ``[x, y, z, l, w, h, yaw]`` with (x, y, z) the geometric (gravity) centre and the length
``l`` along the heading ``yaw`` (mmdet3d's LiDAR boxes and our infos). The release stores nuScenes'
``[cx, cy, cz, w, l, h, yaw]`` and rotates its local frame by ``yaw - pi/2`` so that its length also
lies along the heading: the same box with ``w`` and ``l`` swapped in the list.

Written with numpy (one voxels x boxes-of-a-class broadcast per class, chunked over voxels), in the
dtype of the boxes: float32 boxes (the release's dtype, what the pipeline's box structures hold) are
tested in float32, anything else in float64.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

#: ``assign_reason`` codes of :func:`assign_instance_ids` (``return_details=True``), the release's
#: cases (the ``gt_instances`` parity fixture's ``reason_codes``).
REASON_NOT_THING = 0  # stuff, free, others or ignore: no instance
REASON_NO_BOX_OF_CLASS = 1  # a thing voxel, but no box of its class in the frame
REASON_ONE_OVERLAP = 2  # exactly one box of its class overlaps the voxel cube
REASON_SEVERAL_OVERLAPS = 3  # > 1 overlap: argmin of the extent-scaled distance
REASON_NEAREST = 4  # no overlap: the nearest box within max_distance
REASON_TOO_FAR = 5  # no overlap and the nearest box farther than max_distance
#: Keys of the ``return_details`` dict (the fixture's output names).
DETAIL_KEYS: tuple[str, ...] = (
    'instance_ids',
    'assign_reason',
    'overlap_count',
    'assigned_box_index',
    'assign_metric',
    'multi_overlap_tied_boxes',
)


def _box_local(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Offsets of ``points`` (N, 3) in each box's frame (length axis, width axis, z): (N, M, 3)."""
    d = points[:, None, :] - boxes[None, :, :3]
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    lx = c * d[..., 0] + s * d[..., 1]
    ly = -s * d[..., 0] + c * d[..., 1]
    return np.stack([lx, ly, d[..., 2]], axis=-1)


def _check_boxes(boxes: np.ndarray, dtype: np.dtype | None = None) -> np.ndarray:
    boxes = np.asarray(boxes)
    dtype = dtype or (np.float32 if boxes.dtype == np.float32 else np.float64)
    boxes = boxes.astype(dtype, copy=False)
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
    boxes = _check_boxes(boxes, np.float64)
    points = np.asarray(points, dtype=np.float64)[:, :3]
    local = _box_local(points, boxes)
    return np.all(np.abs(local) <= boxes[None, :, 3:6] / 2, axis=-1)


def point_box_distance(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Euclidean distance from each point to each box (0 inside): (N, M) metres, in the boxes' dtype
    (float32 stays float32, else float64)."""
    boxes = _check_boxes(boxes)
    points = np.asarray(points, dtype=boxes.dtype)[:, :3]
    local = _box_local(points, boxes)
    out = np.maximum(np.abs(local) - boxes[None, :, 3:6] / 2, 0)
    return np.linalg.norm(out, axis=-1)


def point_box_axis_relative_distance(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """The release's extent-scaled distance of each point to each box: (N, M), square metres.

    Per box axis the metric distance of the point outside the box's slab (0 inside it) times the
    box's full extent on that axis (``l``, ``w`` or ``h``), then the L2 norm over the three axes.
    0 for a point inside the box.
    """
    boxes = _check_boxes(boxes)
    points = np.asarray(points, dtype=boxes.dtype)[:, :3]
    local = _box_local(points, boxes)
    out = np.maximum(np.abs(local) - boxes[None, :, 3:6] / 2, 0) * boxes[None, :, 3:6]
    return np.linalg.norm(out, axis=-1)


def voxel_box_overlap(
    voxel_min: np.ndarray, voxel_size: Sequence[float] | np.ndarray, boxes: np.ndarray
) -> np.ndarray:
    """Whether each axis-aligned voxel cube and each yaw-only box overlap (closed: touching counts).

    A separating-axis test on the voxel's axes x, y, z and the box's two horizontal axes (exact for
    boxes rotated about z only): a pair is apart only where, on some axis, one shape lies strictly
    beyond the other.

    Args:
        voxel_min: (N, 3) lower corners of the voxels, metres.
        voxel_size: (3,) metres.
        boxes: (M, 7) [x, y, z, l, w, h, yaw], (x, y, z) the gravity centre.

    Returns:
        (N, M) bool.
    """
    boxes = _check_boxes(boxes)
    dt = boxes.dtype
    voxel_min = np.asarray(voxel_min, dtype=dt).reshape(-1, 3)
    size = np.asarray(voxel_size, dtype=dt).reshape(3)
    voxel_max = voxel_min + size
    c, s = np.abs(np.cos(boxes[:, 6])), np.abs(np.sin(boxes[:, 6]))
    half = boxes[:, 3:6] / 2
    # the box's axis-aligned extent against the voxel's faces (axes x, y, z)
    ext = np.stack([c * half[:, 0] + s * half[:, 1], s * half[:, 0] + c * half[:, 1], half[:, 2]], -1)
    lo, hi = boxes[:, :3] - ext, boxes[:, :3] + ext  # (M, 3)
    apart = np.any((hi[None] < voxel_min[:, None]) | (lo[None] > voxel_max[:, None]), axis=-1)
    # the voxel's extent along the box's length and width axes against the box's faces
    centre = voxel_min + size / 2
    local = np.abs(_box_local(centre, boxes)[..., :2])  # (N, M, 2)
    r_len = c * size[0] / 2 + s * size[1] / 2
    r_wid = s * size[0] / 2 + c * size[1] / 2
    apart |= local[..., 0] - r_len[None] > half[None, :, 0]
    apart |= local[..., 1] - r_wid[None] > half[None, :, 1]
    return ~apart


def assign_instance_ids(
    semantics: np.ndarray,
    boxes: np.ndarray,
    box_labels: np.ndarray,
    box_ids: np.ndarray,
    thing_classes: Sequence[int],
    grid_min: Sequence[float],
    voxel_size: Sequence[float],
    max_distance: float = 100.0,
    no_instance_id: int = 0,
    chunk_size: int = 16384,
    return_details: bool = False,
) -> np.ndarray | dict[str, np.ndarray]:
    """Give every thing voxel the id of a GT box of its class (the release's rule, module doc).

    Args:
        semantics: (X, Y, Z) integer classes (axes in the order of ``grid_min`` / ``voxel_size``).
        boxes: (M, 7) [x, y, z, l, w, h, yaw] in the grid's frame, (x, y, z) the gravity centre, the
            length along the heading. Computed in float32 for float32 boxes, else float64.
        box_labels: (M,) class of each box, in the class space of ``semantics``.
        box_ids: (M,) instance id of each box (any value but ``no_instance_id``).
        thing_classes: classes that get instance ids.
        grid_min: (3,) metres of the grid corner: voxel i spans ``[min + i size, min + (i + 1) size]``
            and has its centre at ``min + (i + 0.5) size``.
        voxel_size: (3,) metres.
        max_distance: metres; a thing voxel that overlaps no box of its class takes the nearest one
            only within this distance of its centre (the release's 100; ``inf``: no cap).
        no_instance_id: the id of voxels without an instance (ours 0, the release's -1).
        chunk_size: voxels per broadcast chunk (bounds memory to chunk_size x boxes-of-a-class).
        return_details: also return the reasons of the assignment (below).

    Returns:
        (X, Y, Z) int64 instance ids; with ``return_details`` a dict of (X, Y, Z) arrays:
        ``instance_ids``; ``assign_reason`` int8 (``REASON_*``); ``overlap_count`` int64 (boxes of
        the voxel's class overlapping it, -1 for non-thing voxels); ``assigned_box_index`` int64
        (index into ``boxes``, -1 none); ``assign_metric`` float64 (the minimal extent-scaled
        distance for reason 3, the minimal metric distance for reasons 4 / 5, -1 otherwise);
        ``multi_overlap_tied_boxes`` int64 (reason 3: boxes sharing the minimum, else 0).
    """
    semantics = np.asarray(semantics)
    if semantics.ndim != 3:
        raise ValueError(f'semantics must be (X, Y, Z), got shape {semantics.shape}')
    boxes = np.asarray(boxes)
    boxes = _check_boxes(boxes.reshape(-1, boxes.shape[-1]) if boxes.size else boxes.reshape(0, 7))
    dt = boxes.dtype
    box_labels = np.asarray(box_labels).reshape(-1)
    box_ids = np.asarray(box_ids).reshape(-1)
    if not len(boxes) == len(box_labels) == len(box_ids):
        raise ValueError(
            f'{len(boxes)} boxes, {len(box_labels)} labels and {len(box_ids)} ids differ in number'
        )
    if np.any(box_ids == no_instance_id):
        raise ValueError(f'box ids must differ from no_instance_id={no_instance_id} (it means no instance)')
    if not np.all(np.isfinite(boxes)):
        raise ValueError('boxes hold NaN or inf values')
    if not max_distance >= 0:
        raise ValueError(f'max_distance must be >= 0 metres, got {max_distance}')
    grid_min = np.asarray(grid_min, dtype=dt).reshape(3)
    voxel_size = np.asarray(voxel_size, dtype=dt).reshape(3)
    if np.any(voxel_size <= 0):
        raise ValueError(f'voxel_size must be > 0, got {voxel_size.tolist()}')

    shape = semantics.shape
    flat_sem = semantics.reshape(-1)
    ids_out = np.full(flat_sem.size, no_instance_id, dtype=np.int64)
    if return_details:
        reason = np.full(flat_sem.size, REASON_NOT_THING, dtype=np.int8)
        count_out = np.full(flat_sem.size, -1, dtype=np.int64)
        index_out = np.full(flat_sem.size, -1, dtype=np.int64)
        metric_out = np.full(flat_sem.size, -1.0, dtype=np.float64)
        tied_out = np.zeros(flat_sem.size, dtype=np.int64)
    for cls in thing_classes:
        vox = np.nonzero(flat_sem == cls)[0]
        if vox.size == 0:
            continue
        sel = np.nonzero(box_labels == cls)[0]
        if sel.size == 0:  # rule 1: no box of the class
            if return_details:
                reason[vox], count_out[vox] = REASON_NO_BOX_OF_CLASS, 0
            continue
        cb = boxes[sel]
        for start in range(0, vox.size, chunk_size):
            v = vox[start : start + chunk_size]
            ijk = np.stack(np.unravel_index(v, shape), axis=1).astype(dt)
            vmin = ijk * voxel_size + grid_min  # the release's voxel bounds / centres
            centres = (ijk + 0.5) * voxel_size + grid_min
            overlap = voxel_box_overlap(vmin, voxel_size, cb)  # (n, m)
            count = overlap.sum(axis=1)
            choice = np.full(v.size, -1, dtype=np.int64)
            one = count == 1
            choice[one] = np.argmax(overlap[one], axis=1)
            none, many = count == 0, count > 1
            if none.any():  # rules 4 / 5: nearest box by metric distance, within max_distance
                dist = point_box_distance(centres[none], cb)
                nearest, best = np.argmin(dist, axis=1), dist.min(axis=1)
                ok = best <= max_distance
                choice[np.nonzero(none)[0][ok]] = nearest[ok]
            if many.any():  # rule 3: extent-scaled distance over all boxes of the class
                rel = point_box_axis_relative_distance(centres[many], cb)
                choice[many] = np.argmin(rel, axis=1)
            assigned = choice >= 0
            ids_out[v[assigned]] = box_ids[sel[choice[assigned]]]
            if return_details:
                r = np.full(v.size, REASON_ONE_OVERLAP, dtype=np.int8)
                met = np.full(v.size, -1.0)
                tied = np.zeros(v.size, dtype=np.int64)
                if none.any():
                    r[none] = np.where(ok, REASON_NEAREST, REASON_TOO_FAR)
                    met[none] = best
                if many.any():
                    r[many] = REASON_SEVERAL_OVERLAPS
                    low = rel.min(axis=1)
                    met[many] = low
                    tied[many] = (rel == low[:, None]).sum(axis=1)
                reason[v], count_out[v], metric_out[v], tied_out[v] = r, count, met, tied
                index_out[v[assigned]] = sel[choice[assigned]]
    if not return_details:
        return ids_out.reshape(shape)
    arrays = (ids_out, reason, count_out, index_out, metric_out, tied_out)
    return {k: a.reshape(shape) for k, a in zip(DETAIL_KEYS, arrays, strict=True)}
