"""Helpers the models use to build their sub-modules from config dicts and to read data samples."""

from .sample_meta import (
    gravity_centre_boxes,
    grid_boxes,
    grid_pose,
    meta,
    sequence_start,
    stack_field,
    stack_meta,
    timestamp,
)
from .shared_config import inject_shared

__all__ = [
    'gravity_centre_boxes',
    'grid_boxes',
    'grid_pose',
    'inject_shared',
    'meta',
    'sequence_start',
    'stack_field',
    'stack_meta',
    'timestamp',
]
