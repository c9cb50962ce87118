"""Stateful trackers: the runtime tracker of tracking by attention and the association baselines
(the neural heads they read are in :mod:`..tracking_heads`, the track state in :mod:`lags.structures`)."""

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
from .runtime_tracker import (
    LaGSRuntimeTracker,
    LaGSTrackBoxes,
    LaGSTrackerOutput,
    LaGSTrackFrame,
    instances_from_decoded,
)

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
    'LaGSTrackerOutput',
    'instances_from_decoded',
]
