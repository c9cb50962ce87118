"""Per-Frame baseline as an associator: every instance starts a fresh track in every frame.

The online Per-Frame baseline of the detector is ``LaGSRuntimeTracker(per_frame=True)``; this one is
the same rule for ``tools/track_offline.py`` and for single-frame models without track queries.
"""

from __future__ import annotations

import numpy as np
from mmdet3d.registry import MODELS

from .base import AssocFrame, LaGSAssociator


@MODELS.register_module()
class LaGSPerFrameAssociator(LaGSAssociator):
    """Fresh, never repeated ids for every instance of every frame (the floor of Table I)."""

    def _associate(self, frame: AssocFrame) -> np.ndarray:
        return np.array([self.new_id() for _ in range(len(frame))], dtype=np.int64)
