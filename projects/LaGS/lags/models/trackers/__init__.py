"""Stateful trackers: the runtime tracker of tracking by attention (``LaGSTracking``) and the
association baselines (``LaGSAssociationTracker``; the classes in :mod:`.associators`). The neural
heads they read are in :mod:`..tracking_heads`, the track state in :mod:`lags.structures`."""

from .associators import ASSOCIATORS, AssocFrame, LaGSAssociator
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
    'LaGSAssociator',
    'LaGSRuntimeTracker',
    'LaGSTrackBoxes',
    'LaGSTrackFrame',
    'LaGSTrackerOutput',
    'instances_from_decoded',
]
