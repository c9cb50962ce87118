"""Plain data structures shared by several stages (no registry entries): the grid, the class
lists, the per-track state and the ego-motion transforms."""

from .ego_motion import relative_pose, transform_points
from .gaussian_memory import NO_INSTANCE_ID, LaGSGaussianMemory
from .grid_spec import GRID_FRAMES, GridSpec
from .panoptic_classes import NO_GT, PanopticClasses, thing_logit_index
from .track_instances import BOX_DIMS, UNBORN_ID, LaGSTrackInstances

__all__ = [
    'BOX_DIMS',
    'GRID_FRAMES',
    'NO_GT',
    'NO_INSTANCE_ID',
    'UNBORN_ID',
    'GridSpec',
    'LaGSGaussianMemory',
    'LaGSTrackInstances',
    'PanopticClasses',
    'relative_pose',
    'thing_logit_index',
    'transform_points',
]
