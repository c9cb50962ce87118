"""CTVIS-style association (Ying et al., ICCV 2023), written from its paper.

As MinVIS (Hungarian on cosine similarity, a threshold below which a track starts), but against a
memory bank: each track keeps the momentum average of its embeddings, ``bank = m * bank + (1 - m)
* new``, and survives ``max_age`` unmatched frames. The embeddings are learned contrastively on
clips (:class:`~lags.models.losses.CTVISContrastiveLoss`: same GT id positive, others negative) on
the output of :class:`~lags.models.tracking_heads.CTVISEmbedHead`.
"""

from __future__ import annotations

import numpy as np
from mmdet3d.registry import MODELS

from ...losses.ctvis_contrastive_loss import CTVISContrastiveLoss  # noqa: F401  (registers the loss)
from .minvis import LaGSMinVISAssociator


@MODELS.register_module()
class LaGSCTVISAssociator(LaGSMinVISAssociator):
    """MinVIS matching against momentum-averaged track embeddings.

    Args:
        grid: the voxel grid.
        sim_thr: minimum cosine similarity of a match.
        momentum: weight of the bank in the update (CTVIS: 0.8 in this repository's configs).
        max_age: frames a track survives unmatched in the memory bank.
        same_class: also require the same class.
    """

    def __init__(
        self, grid, sim_thr: float = 0.85, momentum: float = 0.8, max_age: int = 5, same_class: bool = False
    ) -> None:
        if not 0.0 <= momentum < 1.0:
            raise ValueError(f'LaGSCTVISAssociator: momentum must be in [0, 1), got {momentum}')
        self.momentum = float(momentum)
        super().__init__(grid, sim_thr=sim_thr, max_age=max_age, same_class=same_class)

    def _update_embedding(self, old: np.ndarray, new: np.ndarray) -> np.ndarray:
        return self.momentum * old + (1.0 - self.momentum) * new
