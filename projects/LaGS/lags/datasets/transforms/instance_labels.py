"""``LaGSBuildInstanceLabels``: per-voxel instance ids from the frame's GT boxes (the release's rule).

The authors' release does not read instance ids from the label files for nuScenes: it rebuilds them
from the boxes and the Occ3D semantics (``occupancy.BuildInstanceLabels``, in its training and its
evaluation pipelines), with all annotated boxes of the frame (also those without LiDAR / radar
points, no range filter). This transform does the same at load time, so the paper configs' labels
follow the rule of the configuration, whatever rule built the ``instances`` of the label files.
The rule itself is :func:`lags.datasets.converters.assign_instance_ids` (docs/data.md).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from mmcv.transforms import BaseTransform
from mmdet3d.registry import TRANSFORMS

from ..converters.box_assignment import assign_instance_ids


def _frame_boxes(results: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The frame's boxes as (M, 7) [x, y, z, l, w, h, yaw] (gravity centre) in their own dtype,
    labels (M,) and instance ids (M,), from ``results`` or ``ann_info`` / ``eval_ann_info``."""
    ann = results.get('ann_info') or results.get('eval_ann_info') or {}
    boxes = results.get('gt_bboxes_3d', ann.get('gt_bboxes_3d'))
    labels = results.get('gt_labels_3d', ann.get('gt_labels_3d'))
    ids = results.get('gt_instance_ids', ann.get('instance_ids'))
    if boxes is None or labels is None or ids is None:
        raise KeyError(
            f'LaGSBuildInstanceLabels: sample {results.get("token", "?")} lacks its boxes, labels or '
            'instance ids (gt_bboxes_3d, gt_labels_3d, gt_instance_ids or ann_info / eval_ann_info); '
            'the dataset loads them (test mode: load_eval_anns=True)'
        )
    if hasattr(boxes, 'gravity_center'):  # mmdet3d box structure (LiDAR boxes: bottom centre)
        arr = np.concatenate(
            [
                boxes.gravity_center.numpy(),
                boxes.dims.numpy(),
                boxes.yaw.numpy()[:, None],
            ],
            axis=1,
        )
    else:  # a plain (M, >= 7) array of gravity-centred boxes
        arr = np.asarray(boxes)
        if arr.ndim != 2 or arr.shape[1] < 7:
            raise ValueError(f'LaGSBuildInstanceLabels: gt_bboxes_3d must be (M, >= 7), got {arr.shape}')
        arr = arr[:, :7]
    return arr, np.asarray(labels, dtype=np.int64).reshape(-1), np.asarray(ids, dtype=np.int64).reshape(-1)


@TRANSFORMS.register_module()
class LaGSBuildInstanceLabels(BaseTransform):
    """Rebuild ``gt_pano_inst`` from ``gt_pano_sem`` and the frame's GT boxes (the release's rule).

    Runs after ``LaGSLoadOccPanopticGT`` and ``LaGSGridFrame`` (the boxes must be in the grid's
    frame) and before anything that filters boxes (``LaGSDropInstancesWithoutOccupancy``, a range
    filter): the release assigns voxels among all annotated boxes of the frame.

    Required keys: ``gt_pano_sem`` (X, Y, Z) int classes; ``grid_frame`` (set by ``LaGSGridFrame``);
    the boxes ``gt_bboxes_3d`` (mmdet3d boxes or (M, >= 7) gravity-centred arrays), ``gt_labels_3d``
    (classes of ``gt_pano_sem``'s space) and ``gt_instance_ids`` (> 0), in ``results`` or its
    ``ann_info`` / ``eval_ann_info``; ``occ_range`` (6,) and ``voxel_size`` (3,) metres unless given.
    Modified key: ``gt_pano_inst`` (X, Y, Z) int64, 0 = no instance.

    The assignment runs in the boxes' dtype (float32 boxes from the dataset, as the release).

    Args:
        thing_classes: the classes that get instance ids (Occ3D-nuScenes: 1..10).
        max_distance: metres; a thing voxel that overlaps no box of its class takes the nearest
            one only if its centre is at most this far from it (release: 100), else no instance.
        occ_range: [x_min, y_min, z_min, x_max, y_max, z_max] of the grid (None: ``results``).
        voxel_size: (3,) metres (None: ``results``).
        chunk_size: voxels per broadcast chunk (memory bound).
    """

    def __init__(
        self,
        thing_classes: Sequence[int],
        max_distance: float = 100.0,
        occ_range: Sequence[float] | None = None,
        voxel_size: Sequence[float] | None = None,
        chunk_size: int = 16384,
    ) -> None:
        self.thing_classes = tuple(int(c) for c in thing_classes)
        if not self.thing_classes:
            raise ValueError('LaGSBuildInstanceLabels: thing_classes is empty')
        if not float(max_distance) >= 0:
            raise ValueError(f'LaGSBuildInstanceLabels: max_distance must be >= 0 m, got {max_distance}')
        self.max_distance = float(max_distance)
        self.occ_range = None if occ_range is None else [float(v) for v in occ_range]
        self.voxel_size = None if voxel_size is None else [float(v) for v in voxel_size]
        if self.occ_range is not None and len(self.occ_range) != 6:
            raise ValueError(f'LaGSBuildInstanceLabels: occ_range must have 6 values, got {occ_range}')
        if self.voxel_size is not None and len(self.voxel_size) != 3:
            raise ValueError(f'LaGSBuildInstanceLabels: voxel_size must have 3 values, got {voxel_size}')
        self.chunk_size = int(chunk_size)

    def _geometry(self, results: dict) -> tuple[list[float], list[float]]:
        occ_range = self.occ_range if self.occ_range is not None else results.get('occ_range')
        voxel_size = self.voxel_size if self.voxel_size is not None else results.get('voxel_size')
        if occ_range is None or voxel_size is None:
            raise KeyError(
                f"LaGSBuildInstanceLabels: sample {results.get('token', '?')} has no 'occ_range' / "
                "'voxel_size' (the dataset sets them from the info metainfo); pass them as arguments"
            )
        occ_range = [float(v) for v in occ_range]
        voxel_size = [float(v) for v in voxel_size]
        if len(occ_range) != 6 or len(voxel_size) != 3:
            raise ValueError(
                f'LaGSBuildInstanceLabels: occ_range {occ_range} / voxel_size {voxel_size} must have '
                '6 / 3 values'
            )
        return occ_range, voxel_size

    def transform(self, results: dict) -> dict:
        if 'gt_pano_sem' not in results:
            raise KeyError('LaGSBuildInstanceLabels needs gt_pano_sem: run LaGSLoadOccPanopticGT before it')
        if 'grid_frame' not in results:
            raise KeyError(
                'LaGSBuildInstanceLabels needs the boxes in the grid frame: run LaGSGridFrame before it'
            )
        sem = np.asarray(results['gt_pano_sem'])
        occ_range, voxel_size = self._geometry(results)
        expected = np.round((np.subtract(occ_range[3:], occ_range[:3])) / voxel_size).astype(int)
        if tuple(expected) != sem.shape:
            raise ValueError(
                f'LaGSBuildInstanceLabels: gt_pano_sem has shape {sem.shape}, but occ_range {occ_range} '
                f'at voxel_size {voxel_size} gives {tuple(expected.tolist())}'
            )
        boxes, labels, ids = _frame_boxes(results)
        if not len(boxes) == len(labels) == len(ids):
            raise ValueError(
                f'LaGSBuildInstanceLabels: {len(boxes)} boxes, {len(labels)} labels and {len(ids)} '
                'instance ids differ in number'
            )
        results['gt_pano_inst'] = assign_instance_ids(
            sem,
            boxes,
            labels,
            ids,
            self.thing_classes,
            occ_range[:3],
            voxel_size,
            max_distance=self.max_distance,
            chunk_size=self.chunk_size,
        )
        return results

    def __repr__(self) -> str:
        return (
            f'{self.__class__.__name__}(thing_classes={self.thing_classes}, '
            f'max_distance={self.max_distance}, occ_range={self.occ_range}, voxel_size={self.voxel_size})'
        )
