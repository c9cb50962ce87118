"""Per-Frame baseline (the paper's lower bound of Table I): every instance starts a fresh track in
every frame. The one Per-Frame of the package: ``LaGSAssociationTracker`` with this associator (on
stage-1 or stage-2 weights, decoded without track queries) and ``tools/track_offline.py perframe``.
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
