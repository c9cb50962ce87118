"""Occ3D-Waymo with TrackOcc's instance labels (``pano_voxel04``)."""

from __future__ import annotations

from mmdet3d.registry import DATASETS

from .occ3d_classes import OCC3D_WAYMO_CLASSES, OCC3D_WAYMO_PALETTE, OCC3D_WAYMO_THING_CLASSES, class_metainfo
from .occ3d_nuscenes_dataset import Occ3DPanopticNuScenesDataset

WAYMO_CAMERA_NAMES: tuple[str, ...] = (
    'CAM_FRONT',
    'CAM_FRONT_LEFT',
    'CAM_FRONT_RIGHT',
    'CAM_SIDE_LEFT',
    'CAM_SIDE_RIGHT',
)


@DATASETS.register_module()
class Occ3DPanopticWaymoDataset(Occ3DPanopticNuScenesDataset):
    """Occ3D-Waymo 4D panoptic occupancy: 16 classes (15 = free), things vehicle, pedestrian,
    cyclist; 5 cameras; infos converted by ``tools/create_data.py waymo``.

    Same items as :class:`Occ3DPanopticNuScenesDataset`. With ``fold_infov`` (default), every
    frame carries ``fold_infov=True`` so that ``LaGSLoadOccPanopticGT`` evaluates on
    ``mask_camera & infov`` (the Waymo evaluation region of docs/metrics.md).
    """

    METAINFO = dict(
        **class_metainfo(OCC3D_WAYMO_CLASSES, OCC3D_WAYMO_THING_CLASSES, OCC3D_WAYMO_PALETTE), dataset='waymo'
    )
    DEFAULT_CAMERAS = WAYMO_CAMERA_NAMES

    def __init__(self, *args, fold_infov: bool = True, **kwargs) -> None:
        self.fold_infov = fold_infov
        super().__init__(*args, **kwargs)

    def parse_data_info(self, info: dict) -> dict:
        info = super().parse_data_info(info)
        info['fold_infov'] = self.fold_infov
        return info
