"""``LaGSGridFrame``: moves a frame's geometry into the frame of the voxel grid.

The camera matrices of mmdet3d's infos map LiDAR-frame points (``lidar2cam``, ``lidar2img``) and the
GT boxes are LiDAR-frame boxes, while a dataset's occupancy labels may live in another frame
(Occ3D-nuScenes: the ego frame). This transform writes the grid-frame versions that the model uses,
so the model never converts frames itself:

- ``grid_frame``: ``'lidar'`` or ``'ego'`` (the model checks it equals ``model.grid.frame``);
- ``lidar2grid`` (4, 4): identity or ``lidar2ego``;
- ``grid2cam`` / ``grid2img`` (N, 4, 4): ``lidar2cam`` / ``lidar2img`` times ``inv(lidar2grid)``;
- ``img2grid`` (N, 4, 4): ``inv(grid2img)`` in float64, the lifting's ``image_to_ego`` (the released
  ``inv(K' @ lidar2cam @ inv(lidar2ego))``: each camera through its own ego pose at its own timestamp,
  as the infos' ``lidar2cam`` is; the model rounds it to float32 once, as the release does);
- ``cam2grid`` (N, 4, 4): the static calibrated camera -> grid frame, ``cam2ego`` (``'ego'``) or
  ``inv(lidar2ego) @ cam2ego`` (``'lidar'``), for the depth net's camera vector (results without
  ``cam2ego`` use ``lidar2ego @ inv(lidar2cam)``, as ``LaGSLoadMultiViewImages`` does for Waymo);
- ``grid2global`` (4, 4): the grid frame's pose (``ego2global [@ lidar2ego]``), for tracking;
- ``gt_bboxes_3d``: the boxes moved into the grid frame (``LiDARInstance3DBoxes`` keep their type;
  for ``'lidar'`` they are unchanged).

``lidar2img`` / ``lidar2cam`` stay as they are (the depth targets project LiDAR points with them).
It runs after every transform that changes the camera matrices (``LaGSImageAug``), before
``LaGSPackOccInputs``.
"""

from __future__ import annotations

import numpy as np
import torch
from mmcv.transforms import BaseTransform
from mmdet3d.registry import TRANSFORMS

from ...structures import GRID_FRAMES


def _matrix(results: dict, key: str, shape: tuple[int, ...] | None = None) -> np.ndarray:
    if key not in results:
        raise KeyError(
            f'LaGSGridFrame needs {key!r} (has {sorted(results)}); load it with LaGSLoadMultiViewImages '
            'and the dataset infos'
        )
    value = np.asarray(results[key], dtype=np.float64)
    if shape is not None and value.shape[-len(shape) :] != shape:
        raise ValueError(f'LaGSGridFrame: {key} must end in {shape}, got {value.shape}')
    return value


@TRANSFORMS.register_module()
class LaGSGridFrame(BaseTransform):
    """Writes the grid-frame camera matrices, pose and GT boxes of a frame (see the module doc).

    Args:
        frame: the frame of the dataset's voxel grid and labels, ``'lidar'`` or ``'ego'``.
    """

    def __init__(self, frame: str = 'lidar') -> None:
        if frame not in GRID_FRAMES:
            raise ValueError(f'LaGSGridFrame: frame {frame!r} is unknown; allowed: {GRID_FRAMES}')
        self.frame = frame

    def transform(self, results: dict) -> dict:
        lidar2img = _matrix(results, 'lidar2img', (4, 4))
        lidar2cam = _matrix(results, 'lidar2cam', (4, 4))
        ego2global = _matrix(results, 'ego2global', (4, 4)) if 'ego2global' in results else None
        lidar2ego = (
            _matrix(results, 'lidar2ego', (4, 4)) if results.get('lidar2ego') is not None else np.eye(4)
        )
        cam2ego = (
            _matrix(results, 'cam2ego', (4, 4))
            if results.get('cam2ego') is not None
            else lidar2ego @ np.linalg.inv(lidar2cam)
        )
        results['grid_frame'] = self.frame
        if self.frame == 'lidar':
            results['lidar2grid'] = np.eye(4)
            results['grid2img'] = lidar2img.copy()
            results['grid2cam'] = lidar2cam.copy()
            results['img2grid'] = np.linalg.inv(lidar2img)
            results['cam2grid'] = np.linalg.inv(lidar2ego) @ cam2ego
            if ego2global is not None:
                # torch float64 matmul, as the tracker's pose arithmetic
                pose = torch.from_numpy(ego2global) @ torch.from_numpy(lidar2ego)
                results['grid2global'] = pose.numpy()
            return results
        grid2lidar = np.linalg.inv(lidar2ego)
        results['lidar2grid'] = lidar2ego
        results['grid2img'] = lidar2img @ grid2lidar
        results['grid2cam'] = lidar2cam @ grid2lidar
        results['img2grid'] = np.linalg.inv(results['grid2img'])
        results['cam2grid'] = cam2ego.copy()
        if ego2global is not None:
            results['grid2global'] = ego2global.copy()
        self._move_boxes(results, lidar2ego)
        return results

    @staticmethod
    def _move_boxes(results: dict, lidar2ego: np.ndarray) -> None:
        ann = results.get('ann_info') or results.get('eval_ann_info') or {}
        holder = results if 'gt_bboxes_3d' in results else ann
        boxes = holder.get('gt_bboxes_3d')
        if boxes is None or len(boxes) == 0:
            return
        moved = boxes.clone()
        rot = torch.as_tensor(lidar2ego[:3, :3], dtype=moved.tensor.dtype)
        moved.rotate(rot.T)  # mmdet3d rotates as points @ rot_mat_T (also yaw and velocity)
        moved.translate(torch.as_tensor(lidar2ego[:3, 3], dtype=moved.tensor.dtype))
        results['gt_bboxes_3d'] = moved
        if holder is ann:  # the packer reads labels / ids beside the boxes it takes
            results.setdefault('gt_labels_3d', ann.get('gt_labels_3d'))
            results.setdefault('gt_instance_ids', ann.get('instance_ids'))

    def __repr__(self) -> str:
        return f'{self.__class__.__name__}(frame={self.frame!r})'
