from .associators import (
    ASSOCIATORS,
    AssocFrame,
    LaGSAB3DMOTAssociator,
    LaGSAssociator,
    LaGSCTVISAssociator,
    LaGSLCAAssociator,
    LaGSMinVISAssociator,
    LaGSPerFrameAssociator,
)
from .ego_motion import propagate_points, relative_pose, rotate_xy, transform_boxes, transform_points
from .pf_track_refiner import PFTrackRefiner
from .pf_track_refiner_loss import PFTrackRefinerLoss
from .runtime_tracker import LaGSRuntimeTracker, LaGSTrackerOutput
from .track_instances import LaGSTrackInstances

__all__ = [
    'ASSOCIATORS',
    'AssocFrame',
    'LaGSAB3DMOTAssociator',
    'LaGSAssociator',
    'LaGSCTVISAssociator',
    'LaGSLCAAssociator',
    'LaGSMinVISAssociator',
    'LaGSPerFrameAssociator',
    'LaGSRuntimeTracker',
    'LaGSTrackInstances',
    'LaGSTrackerOutput',
    'PFTrackRefiner',
    'PFTrackRefinerLoss',
    'propagate_points',
    'relative_pose',
    'rotate_xy',
    'transform_boxes',
    'transform_points',
]
