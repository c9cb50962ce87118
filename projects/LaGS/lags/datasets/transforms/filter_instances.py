"""Dropping of box labels whose instance has no visible occupied voxel (training only)."""

from __future__ import annotations

import numpy as np
import torch
from mmcv.transforms import BaseTransform
from mmdet3d.registry import TRANSFORMS

#: Per-instance label entries filtered together, looked up in ``results`` and ``results['ann_info']``.
INSTANCE_KEYS: tuple[tuple[str, str], ...] = (
    ('gt_bboxes_3d', 'gt_bboxes_3d'),
    ('gt_labels_3d', 'gt_labels_3d'),
    ('gt_instance_ids', 'instance_ids'),
)


@TRANSFORMS.register_module()
class LaGSDropInstancesWithoutOccupancy(BaseTransform):
    """Keep only the instances that own at least ``min_voxels`` voxels inside the visibility mask.

    The authors' release drops, before training, every box whose instance id labels fewer than one
    voxel of the camera-visible grid (``occupancy.DropLabelsWithoutOccupancy(mask=camera)``), then
    resamples frames left without boxes (``DropSamplesWithoutGtBoxes``). Such instances can never be
    matched to a predicted mask, so supervising them only teaches the queries to fire on empty space.

    Required keys: ``gt_pano_inst`` (X, Y, Z) int instance ids (0 = none), the mask ``mask_key``
    (X, Y, Z) bool (None: no mask), and the instance ids ``gt_instance_ids`` / ``ann_info['instance_ids']``.
    Modified keys: ``gt_bboxes_3d``, ``gt_labels_3d``, ``gt_instance_ids`` and the same entries of
    ``ann_info`` (those present), all indexed by the same keep mask. The voxel labels are unchanged.

    Args:
        mask_key: results key of the visibility mask (release: ``mask_camera``); None: all voxels.
        min_voxels: least number of visible voxels an instance needs (release: 1).
        drop_empty: return None (mmengine resamples the item) when no instance is left (release).
    """

    def __init__(
        self, mask_key: str | None = 'mask_camera', min_voxels: int = 1, drop_empty: bool = True
    ) -> None:
        if min_voxels < 1:
            raise ValueError(f'min_voxels must be >= 1, got {min_voxels}')
        self.mask_key = mask_key
        self.min_voxels = int(min_voxels)
        self.drop_empty = bool(drop_empty)

    @staticmethod
    def _instance_ids(results: dict) -> np.ndarray:
        ann = results.get('ann_info') or {}
        ids = results.get('gt_instance_ids', ann.get('instance_ids'))
        if ids is None:
            raise KeyError(
                f"sample {results.get('token', '?')}: no instance ids ('gt_instance_ids' or "
                "ann_info['instance_ids']) to filter"
            )
        return np.asarray(ids, dtype=np.int64)

    def visible_counts(self, results: dict, ids: np.ndarray) -> np.ndarray:
        """(M,) number of voxels inside the mask labelled with each of the M instance ids."""
        inst = np.asarray(results['gt_pano_inst'])
        if self.mask_key is not None:
            mask = np.asarray(results[self.mask_key], dtype=bool)
            if mask.shape != inst.shape:
                raise ValueError(
                    f'{self.mask_key} has shape {mask.shape}, gt_pano_inst {inst.shape}: they must match'
                )
            inst = inst[mask]
        voxel_ids = inst.ravel()
        uniq, counts = np.unique(voxel_ids[voxel_ids > 0], return_counts=True)
        per_id = dict(zip(uniq.tolist(), counts.tolist()))
        return np.array([per_id.get(int(i), 0) for i in ids], dtype=np.int64)

    @staticmethod
    def _select(values, keep: np.ndarray):
        if isinstance(values, np.ndarray):
            return values[keep]
        if isinstance(values, torch.Tensor) or hasattr(values, 'tensor'):  # tensors, mmdet3d boxes
            return values[torch.from_numpy(keep)]
        return [v for v, k in zip(values, keep) if k]

    def transform(self, results: dict) -> dict | None:
        ids = self._instance_ids(results)
        keep = self.visible_counts(results, ids) >= self.min_voxels
        for top_key, _ in INSTANCE_KEYS:
            if top_key in results:
                results[top_key] = self._select(results[top_key], keep)
        ann = results.get('ann_info')
        if isinstance(ann, dict):
            # a new dict: the info a dataset hands out may be shared with other items
            results['ann_info'] = {
                k: self._select(v, keep) if k in {a for _, a in INSTANCE_KEYS} else v for k, v in ann.items()
            }
        if self.drop_empty and not keep.any():
            return None
        return results

    def __repr__(self) -> str:
        return (
            f'{self.__class__.__name__}(mask_key={self.mask_key!r}, min_voxels={self.min_voxels}, '
            f'drop_empty={self.drop_empty})'
        )
