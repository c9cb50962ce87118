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
from .ego_motion import relative_pose, transform_points
from .pf_track_refiner import PFTrackRefiner
from .pf_track_refiner_loss import PFTrackRefinerLoss
from .pf_track_st_reasoner import PFTrackSTReasoner, STReasonerOutput, time_stamp_encoding
from .released_box_code import boxes_to_released_code, released_code_to_boxes
from .runtime_tracker import LaGSRuntimeTracker, LaGSTrackBoxes, LaGSTrackerOutput, LaGSTrackFrame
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
    'LaGSTrackBoxes',
    'LaGSTrackFrame',
    'LaGSTrackInstances',
    'LaGSTrackerOutput',
    'PFTrackRefiner',
    'PFTrackRefinerLoss',
    'PFTrackSTReasoner',
    'STReasonerOutput',
    'boxes_to_released_code',
    'released_code_to_boxes',
    'time_stamp_encoding',
    'relative_pose',
    'transform_points',
]
