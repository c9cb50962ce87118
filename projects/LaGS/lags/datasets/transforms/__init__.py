"""Data transforms of LaGS (registered in mmdet3d's ``TRANSFORMS``).

A frame goes through: ``LoadPointsFromFile`` (mmdet3d) -> :class:`LaGSLoadMultiViewImages` ->
:class:`LaGSImageAug` (optional) -> :class:`LaGSPointsToDepth` -> :class:`LaGSLoadOccPanopticGT`
-> :class:`LaGSGridFrame` -> :class:`LaGSBuildInstanceLabels` (nuScenes) -> :class:`LaGSPackOccInputs`.
Keys and shapes are documented in each module and in docs/data.md.
"""

from .depth_map import LaGSPointsToDepth, points_to_depth_maps
from .filter_instances import LaGSDropInstancesWithoutOccupancy
from .formatting import LaGSPackOccInputs
from .grid_frame import LaGSGridFrame
from .image_aug import LaGSImageAug
from .instance_labels import LaGSBuildInstanceLabels
from .loading_images import NUSCENES_CAMERA_NAMES, LaGSLoadMultiViewImages
from .loading_occ import LaGSLoadOccPanopticGT

__all__ = [
    'NUSCENES_CAMERA_NAMES',
    'LaGSBuildInstanceLabels',
    'LaGSDropInstancesWithoutOccupancy',
    'LaGSGridFrame',
    'LaGSImageAug',
    'LaGSLoadMultiViewImages',
    'LaGSLoadOccPanopticGT',
    'LaGSPackOccInputs',
    'LaGSPointsToDepth',
    'points_to_depth_maps',
]
