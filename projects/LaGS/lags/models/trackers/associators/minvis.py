"""MinVIS-style association (Huang et al., NeurIPS 2022), written from its paper.

Instance-query embeddings of frame t are matched to the tracks' embeddings by the Hungarian
algorithm on cosine similarity; a pair below ``sim_thr`` is not matched and the instance starts a
new track. MinVIS matches consecutive frames only: a track unseen for more than ``max_age`` frames
is dropped (default 1: only the previous frame's tracks). Embeddings are compared as given, so no
ego-motion compensation is involved.
"""

from __future__ import annotations

import numpy as np
from mmdet3d.registry import MODELS

from .base import AssocFrame, LaGSAssociator, match

#: Guards the normalisation of an all-zero embedding.
NORM_EPS = 1e-12


def cosine_similarity(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, C), (M, C) -> (N, M) cosine similarities."""
    a = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), NORM_EPS)
    b = b / np.maximum(np.linalg.norm(b, axis=1, keepdims=True), NORM_EPS)
    return a @ b.T


@MODELS.register_module()
class LaGSMinVISAssociator(LaGSAssociator):
    """Hungarian matching of query embeddings by cosine similarity.

    Args:
        grid: the voxel grid.
        sim_thr: minimum cosine similarity of a match (MinVIS: 0.85 here, the issue's default).
        max_age: frames a track may go unmatched and still be matched (1: previous frame only).
        same_class: also require the same class (off in MinVIS).
    """

    def __init__(self, grid, sim_thr: float = 0.85, max_age: int = 1, same_class: bool = False) -> None:
        if not -1.0 <= sim_thr <= 1.0 or max_age < 1:
            raise ValueError(
                f'{type(self).__name__}: need sim_thr in [-1, 1] and max_age >= 1, got {sim_thr}, {max_age}'
            )
        self.sim_thr, self.max_age, self.same_class = float(sim_thr), int(max_age), bool(same_class)
        super().__init__(grid)

    state_attrs = (*LaGSAssociator.state_attrs, 'tracks')

    def reset(self) -> None:
        # id -> dict(embed (C,), label, age: frames since last matched)
        self.tracks: dict[int, dict] = {}

    def _update_embedding(self, old: np.ndarray, new: np.ndarray) -> np.ndarray:
        """MinVIS keeps the last embedding; CTVIS overrides this with its momentum average."""
        return new

    def _associate(self, frame: AssocFrame) -> np.ndarray:
        if frame.embeddings is None:
            raise ValueError(f'{type(self).__name__} needs AssocFrame.embeddings (instance-query embeddings)')
        ids = np.zeros(len(frame), dtype=np.int64)
        track_ids = list(self.tracks)
        if track_ids and len(frame):
            bank = np.stack([self.tracks[t]['embed'] for t in track_ids])
            sim = cosine_similarity(frame.embeddings, bank)
            ok = sim >= self.sim_thr
            if self.same_class:
                ok &= frame.labels[:, None] == np.array([self.tracks[t]['label'] for t in track_ids])[None]
            for r, c in match(-sim, ok):
                ids[r] = track_ids[c]
        for t in track_ids:
            self.tracks[t]['age'] += 1
        for r in range(len(frame)):
            if ids[r] == 0:
                ids[r] = self.new_id()
                self.tracks[int(ids[r])] = dict(embed=frame.embeddings[r], label=int(frame.labels[r]), age=0)
            else:
                track = self.tracks[int(ids[r])]
                track.update(
                    embed=self._update_embedding(track['embed'], frame.embeddings[r]),
                    label=int(frame.labels[r]),
                    age=0,
                )
        self.tracks = {t: v for t, v in self.tracks.items() if v['age'] < self.max_age}
        return ids
