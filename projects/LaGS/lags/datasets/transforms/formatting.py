"""Packing of one frame into the model's ``inputs`` and an mmdet3d ``Det3DDataSample``."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from mmcv.transforms import BaseTransform
from mmdet3d.registry import TRANSFORMS
from mmdet3d.structures import Det3DDataSample, LiDARInstance3DBoxes
from mmengine.structures import InstanceData

#: Frame-level entries copied into ``data_sample.metainfo`` (those present in the results).
DEFAULT_META_KEYS: tuple[str, ...] = (
    'token',
    'sample_idx',
    'scene_token',
    'scene_name',
    'frame_idx',
    'sequence_start',
    'timestamp',
    'prev',
    'next',
    'ego2global',
    'lidar2ego',
    'lidar2img',
    'grid_frame',
    'lidar2grid',
    'grid2img',
    'grid2cam',
    'img2grid',
    'cam2grid',
    'grid2global',
    'cam2img',
    'lidar2cam',
    'cam2ego',
    'img_aug_mat',
    'img_shape',
    'ori_shape',
    'pad_shape',
    'num_views',
    'cam_names',
    'img_path',
    'lidar_path',
    'occ_path',
    'box_type_3d',
    'occ_range',
    'voxel_size',
)

#: Per-frame dense targets stored as data fields of the data sample.
DENSE_KEYS: tuple[str, ...] = ('gt_pano_sem', 'gt_pano_inst', 'mask_camera', 'mask_lidar', 'gt_depth')


@TRANSFORMS.register_module()
class LaGSPackOccInputs(BaseTransform):
    """Pack a frame for the LaGS model.

    Output ``{'inputs': dict, 'data_samples': Det3DDataSample}``:

    - ``inputs['img']``: (N, 3, H, W) tensor (dtype of ``img``: uint8, or float32);
      ``inputs['points']``: (P, C) float32 tensor when ``points`` is loaded and ``pack_points``;
    - ``data_samples.gt_instances_3d``: ``bboxes_3d`` (``LiDARInstance3DBoxes``, 9 values
      x, y, z (bottom centre), l, w, h, yaw, vx, vy), ``labels_3d`` (M,) int64 Occ3D classes,
      ``instance_ids`` (M,) int64;
    - data fields ``gt_pano_sem`` / ``gt_pano_inst`` (X, Y, Z) int64, ``mask_camera`` /
      ``mask_lidar`` (X, Y, Z) bool, ``gt_depth`` (N, H, W) float32 metres (those loaded);
    - ``metainfo``: ``meta_keys`` present in the results (``token``, ``scene_token``, ``frame_idx``,
      ``sequence_start`` (bool), ``ego2global`` (4, 4), camera matrices (N, 4, 4), ...).

    Args:
        meta_keys: result keys copied into the metainfo.
        pack_points: also pack the LiDAR points into ``inputs['points']``.
    """

    def __init__(self, meta_keys: Sequence[str] = DEFAULT_META_KEYS, pack_points: bool = False) -> None:
        self.meta_keys = tuple(meta_keys)
        self.pack_points = pack_points

    @staticmethod
    def _boxes(results: dict) -> tuple[LiDARInstance3DBoxes, np.ndarray, np.ndarray]:
        ann = results.get('ann_info') or results.get('eval_ann_info') or {}
        boxes = results.get('gt_bboxes_3d', ann.get('gt_bboxes_3d'))
        labels = results.get('gt_labels_3d', ann.get('gt_labels_3d'))
        ids = results.get('gt_instance_ids', ann.get('instance_ids'))
        if boxes is None:
            boxes = LiDARInstance3DBoxes(torch.zeros(0, 9), box_dim=9)
            labels = np.zeros(0, dtype=np.int64)
            ids = np.zeros(0, dtype=np.int64)
        return boxes, np.asarray(labels, dtype=np.int64), np.asarray(ids, dtype=np.int64)

    def transform(self, results: dict) -> dict:
        inputs = {}
        if 'img' in results:
            img = np.ascontiguousarray(results['img'].transpose(0, 3, 1, 2))
            inputs['img'] = torch.from_numpy(img)
        if self.pack_points and 'points' in results:
            pts = results['points']
            inputs['points'] = pts.tensor if hasattr(pts, 'tensor') else torch.as_tensor(np.asarray(pts))
        sample = Det3DDataSample()
        boxes, labels, ids = self._boxes(results)
        gt = InstanceData()
        gt.bboxes_3d = boxes
        gt.labels_3d = torch.from_numpy(labels)
        gt.instance_ids = torch.from_numpy(ids)
        sample.gt_instances_3d = gt
        for key in DENSE_KEYS:
            if key in results:
                sample.set_field(torch.from_numpy(np.ascontiguousarray(results[key])), key)
        # matrices stay float64 numpy: global poses need the precision for ego-motion deltas
        meta = {key: results[key] for key in self.meta_keys if key in results}
        if 'sequence_start' in meta:
            meta['sequence_start'] = bool(meta['sequence_start'])
        sample.set_metainfo(meta)
        return {'inputs': inputs, 'data_samples': sample}

    def __repr__(self) -> str:
        return f'{self.__class__.__name__}(meta_keys={self.meta_keys}, pack_points={self.pack_points})'
