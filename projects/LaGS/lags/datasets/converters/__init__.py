"""Info and 4D panoptic label creation (used by ``tools/create_data.py``)."""

from .box_assignment import (
    assign_instance_ids,
    point_box_axis_relative_distance,
    point_box_distance,
    points_in_boxes,
    voxel_box_overlap,
)
from .nuscenes_converter import boxes_in_frame, create_nuscenes_panoptic_infos, load_scene_splits
from .waymo_converter import create_waymo_panoptic_infos

__all__ = [
    'assign_instance_ids',
    'boxes_in_frame',
    'create_nuscenes_panoptic_infos',
    'create_waymo_panoptic_infos',
    'load_scene_splits',
    'point_box_axis_relative_distance',
    'point_box_distance',
    'points_in_boxes',
    'voxel_box_overlap',
]
