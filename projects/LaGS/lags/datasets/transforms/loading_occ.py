"""Loading of Occ3D panoptic occupancy labels (``labels.npz``) with validation."""

from __future__ import annotations

import numpy as np
from mmcv.transforms import BaseTransform
from mmdet3d.registry import TRANSFORMS

from ..file_io import load_npz


def _mask(arr: np.ndarray, key: str, path: str) -> np.ndarray:
    if arr.dtype == bool:
        return arr
    if not np.issubdtype(arr.dtype, np.integer):
        raise TypeError(f'{path}: {key} must be bool or 0/1 integers, got dtype {arr.dtype}')
    bad = (arr != 0) & (arr != 1)
    if bad.any():
        raise ValueError(f'{path}: {key} must hold 0/1 only, found {np.unique(arr[bad])[:5].tolist()}')
    return arr.astype(bool)


@TRANSFORMS.register_module()
class LaGSLoadOccPanopticGT(BaseTransform):
    """Load and check the 4D panoptic occupancy ground truth of one frame.

    Reads ``results['occ_path']``: an ``.npz`` with ``semantics``, ``instances`` (0 = none),
    ``mask_camera``, ``mask_lidar`` and, for Waymo, ``infov``, each (X, Y, Z) ([X, Y, Z] as Occ3D
    stores them). When ``results['fold_infov']`` is True (the Waymo dataset sets it), the camera
    mask becomes ``mask_camera & infov``, the evaluation region of docs/metrics.md.

    Added keys:

    - ``gt_pano_sem``: (X, Y, Z) int64 classes (``ignore_label`` allowed);
    - ``gt_pano_inst``: (X, Y, Z) int64 instance ids, 0 = no instance;
    - ``mask_camera``, ``mask_lidar``: (X, Y, Z) bool.

    Args:
        grid_shape: expected (X, Y, Z).
        num_classes: semantic classes including ``free`` (18 for Occ3D-nuScenes).
        ignore_label: the one label outside [0, num_classes) that is accepted.
        with_instances: require ``instances`` (False: Occ3D semantic-only files, ids all 0).
        backend_args: mmengine file backend arguments.

    Every error names the file: ``FileNotFoundError`` (missing), ``DataFileError`` (a ValueError:
    not an .npz, truncated, or a damaged key, named), ``KeyError`` (missing keys, named),
    ``ValueError`` / ``TypeError`` (a key of the wrong shape, dtype or values, named).
    """

    def __init__(
        self,
        grid_shape: tuple[int, int, int] = (200, 200, 16),
        num_classes: int = 18,
        ignore_label: int = 255,
        with_instances: bool = True,
        backend_args: dict | None = None,
    ) -> None:
        self.grid_shape = tuple(int(v) for v in grid_shape)
        self.num_classes = num_classes
        self.ignore_label = ignore_label
        self.with_instances = with_instances
        self.backend_args = backend_args

    def transform(self, results: dict) -> dict:
        if 'occ_path' not in results:
            raise KeyError(f"sample {results.get('token', '?')}: no 'occ_path' in the info")
        path = results['occ_path']
        # names the file (and key) when it is missing, not an .npz (e.g. truncated) or damaged
        data = load_npz(path, backend_args=self.backend_args, what='occupancy labels')
        need = ['semantics', 'mask_camera', 'mask_lidar'] + (['instances'] if self.with_instances else [])
        fold = bool(results.get('fold_infov', False))
        if fold:
            need.append('infov')
        missing = [k for k in need if k not in data]
        if missing:
            raise KeyError(f'{path}: missing keys {missing} (has {sorted(data)})')
        for k in need:
            if data[k].shape != self.grid_shape:
                raise ValueError(f'{path}: {k} has shape {data[k].shape}, expected {self.grid_shape}')
        sem = data['semantics']
        if not np.issubdtype(sem.dtype, np.integer):
            raise TypeError(f'{path}: semantics must be integer, got dtype {sem.dtype}')
        sem = sem.astype(np.int64)
        bad = ((sem < 0) | (sem >= self.num_classes)) & (sem != self.ignore_label)
        if bad.any():
            raise ValueError(
                f'{path}: semantics has class ids {np.unique(sem[bad])[:5].tolist()} outside '
                f'[0, {self.num_classes}) and != ignore_label {self.ignore_label}'
            )
        if self.with_instances:
            inst = data['instances']
            if not np.issubdtype(inst.dtype, np.integer):
                raise TypeError(f'{path}: instances must be integer, got dtype {inst.dtype}')
            inst = inst.astype(np.int64)
            if (inst < 0).any():
                raise ValueError(
                    f'{path}: instances has negative ids {np.unique(inst[inst < 0])[:5].tolist()}'
                )
        else:
            inst = np.zeros(self.grid_shape, dtype=np.int64)
        mask_camera = _mask(data['mask_camera'], 'mask_camera', path)
        if fold:
            mask_camera = mask_camera & _mask(data['infov'], 'infov', path)
        results['gt_pano_sem'] = sem
        results['gt_pano_inst'] = inst
        results['mask_camera'] = mask_camera
        results['mask_lidar'] = _mask(data['mask_lidar'], 'mask_lidar', path)
        return results

    def __repr__(self) -> str:
        return (
            f'{self.__class__.__name__}(grid_shape={self.grid_shape}, num_classes={self.num_classes}, '
            f'ignore_label={self.ignore_label}, with_instances={self.with_instances})'
        )
