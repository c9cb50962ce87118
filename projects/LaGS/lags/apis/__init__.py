"""Inference APIs: :class:`LaGSInferencer` (offline ``__call__`` and online ``step``)."""

from .frames import FrameError, LaGSLoadFrameImages, check_rigid, frame_from_info, validate_frame
from .inferencer import DEFAULT_MAX_TIME_GAP_S, LaGSInferencer, info_file_frames, scene_frames

__all__ = [
    'DEFAULT_MAX_TIME_GAP_S',
    'FrameError',
    'LaGSInferencer',
    'LaGSLoadFrameImages',
    'check_rigid',
    'frame_from_info',
    'info_file_frames',
    'scene_frames',
    'validate_frame',
]
