"""The LaGS detectors: single frame (:class:`LaGS`), tracking by attention (:class:`LaGSTracking`)
and the association baselines (:class:`LaGSAssociationTracker`)."""

from .common import SINGLE_FRAME_MODULES, FrozenModulesMixin, LaGSFrameOutput
from .lags import LaGS
from .lags_association import LaGSAssociationTracker
from .lags_tracking import LaGSTracking
from .sge import SGE, SGETracking

__all__ = [
    'SINGLE_FRAME_MODULES',
    'FrozenModulesMixin',
    'LaGS',
    'LaGSAssociationTracker',
    'LaGSFrameOutput',
    'LaGSTracking',
    'SGE',
    'SGETracking',
]
