"""Plain data structures shared by several stages (no registry entries)."""

from .grid_spec import GRID_FRAMES, GridSpec
from .panoptic_classes import NO_GT, PanopticClasses, thing_logit_index

__all__ = ['GRID_FRAMES', 'NO_GT', 'GridSpec', 'PanopticClasses', 'thing_logit_index']
