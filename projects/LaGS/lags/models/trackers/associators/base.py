"""Shared parts of the association baselines (paper, section "Baselines"; docs/baselines.md).

An associator gives track ids to the instances one single-frame model predicts, frame by frame, in
scene order. Its input is one :class:`AssocFrame` per frame: the instances' voxel masks, classes,
optional embeddings, and the grid frame's pose. It returns one positive id per instance (0: the
instance is not reported, its voxels become "no instance"). ``tools/track_offline.py`` feeds it
stored panoptic volumes (:func:`instances_from_panoptic`, :func:`relabel`); the detector
``LaGSAssociationTracker`` hands it each frame's fused prediction through :meth:`LaGSAssociator.track`,
which does the same conversions on the model's tensors.

A sequence starts when the data says so (``AssocFrame.sequence_start``), never from timestamps.
All arithmetic is numpy on the CPU: a frame holds tens of instances.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from torch import Tensor

from ....structures import GridSpec
from ....structures.predictions import track_predictions
from ....structures.tracker_state import TrackerStateMixin

#: Cost given to forbidden pairs (below threshold, other class) before the Hungarian solve; any
#: finite value above every admissible cost works, the pairs are rejected after the solve anyway.
FORBIDDEN_COST = 1e6


@dataclass
class AssocFrame:
    """One frame's predicted instances.

    Attributes:
        masks: (K, X, Y, Z) bool voxel masks over the grid, one per instance.
        labels: (K,) int64 dataset class of each instance.
        pose: (4, 4) float64 grid-frame-to-global pose (``grid2global``).
        sequence_start: True on the first frame of a scene (all tracks are dropped).
        embeddings: (K, C) float instance embeddings (MinVIS / CTVIS), or None.
    """

    masks: np.ndarray
    labels: np.ndarray
    pose: np.ndarray
    sequence_start: bool = False
    embeddings: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.masks = np.asarray(self.masks, dtype=bool)
        self.labels = np.asarray(self.labels, dtype=np.int64).reshape(-1)
        self.pose = np.asarray(self.pose, dtype=np.float64)
        if self.masks.ndim != 4:
            raise ValueError(f'AssocFrame.masks must be (K, X, Y, Z) bool, got shape {self.masks.shape}')
        num = len(self.masks)
        if self.labels.shape != (num,):
            raise ValueError(f'AssocFrame.labels must be ({num},), got {self.labels.shape}')
        if self.pose.shape != (4, 4) or not np.isfinite(self.pose).all():
            raise ValueError(f'AssocFrame.pose must be a finite (4, 4) matrix, got shape {self.pose.shape}')
        if self.embeddings is not None:
            self.embeddings = np.asarray(self.embeddings, dtype=np.float64)
            if self.embeddings.ndim != 2 or len(self.embeddings) != num:
                raise ValueError(f'AssocFrame.embeddings must be ({num}, C), got {self.embeddings.shape}')

    def __len__(self) -> int:
        return len(self.masks)


def match(cost: np.ndarray, admissible: np.ndarray) -> list[tuple[int, int]]:
    """Hungarian matching (``scipy.optimize.linear_sum_assignment``) restricted to admissible pairs.

    Args:
        cost: (N, M) cost of pairing row i with column j (lower is better).
        admissible: (N, M) bool, pairs that may be matched (above threshold, same class, ...).

    Returns:
        the matched (row, column) pairs, all admissible.
    """
    if cost.shape != admissible.shape:
        raise ValueError(f'cost {cost.shape} and admissible {admissible.shape} differ in shape')
    if cost.size == 0 or not admissible.any():
        return []
    rows, cols = linear_sum_assignment(np.where(admissible, cost, FORBIDDEN_COST))
    return [(int(r), int(c)) for r, c in zip(rows, cols) if admissible[r, c]]


def voxel_centres(grid: GridSpec, index: np.ndarray) -> np.ndarray:
    """(N, 3) int voxel indices -> (N, 3) float64 voxel centres in metres (grid frame)."""
    lo, size = np.asarray(grid.min, np.float64), np.asarray(grid.voxel_size, np.float64)
    return lo + (np.asarray(index, np.float64) + 0.5) * size


def transform(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(N, 3) points through a (4, 4) rigid transform."""
    return points @ pose[:3, :3].T + pose[:3, 3]


class LaGSAssociator(TrackerStateMixin):
    """Base class: id bookkeeping and the ``reset`` / ``associate`` / ``get_state`` / ``set_state``
    protocol (a subclass adds what its ``reset`` sets to ``state_attrs``).

    Args:
        grid: the voxel grid (``GridSpec`` or its config dict); the detector passes its own.
    """

    #: True when the method compensates ego motion (the hand tests check these keep static ids).
    compensates_ego_motion = False
    #: What the associator carries between frames (``get_state`` / ``set_state``).
    state_attrs = ('next_id',)

    def __init__(self, grid: GridSpec | Mapping) -> None:
        self.grid = GridSpec.coerce(grid)
        self.next_id = 1
        self.reset()

    def reset(self) -> None:
        """Drops every track (a new sequence); ids keep increasing, so they never repeat."""

    def new_id(self) -> int:
        tid, self.next_id = self.next_id, self.next_id + 1
        return tid

    def check(self, frame: AssocFrame) -> None:
        if tuple(frame.masks.shape[1:]) != self.grid.shape:
            raise ValueError(
                f'{type(self).__name__}: masks of shape {frame.masks.shape[1:]} do not match the grid '
                f'{self.grid.shape}'
            )

    def associate(self, frame: AssocFrame) -> np.ndarray:
        """(K,) int64 track id of each instance of ``frame`` (0: not reported)."""
        self.check(frame)
        if frame.sequence_start:
            self.reset()
        return self._associate(frame)

    def _associate(self, frame: AssocFrame) -> np.ndarray:
        raise NotImplementedError

    def track(self, fused: dict, pose: Tensor, sequence_start: bool, queries: Tensor) -> dict:
        """Track ids for one frame's fused single-frame prediction (batch 1).

        Args:
            fused: ``LaGSPanopticFusionHead``'s result for the frame: ``pano_sem`` / ``pano_inst``
                (X, Y, Z) (instance id = query index + 1), the kept instances' ``inst_query_idx``,
                ``inst_scores``, ``inst_labels`` (dataset classes), ``inst_boxes`` (K, 9).
            pose: (4, 4) ``grid2global`` of the frame; sequence_start: the data's flag.
            queries: (Q, C) each instance query's embedding (MinVIS / CTVIS compare them).

        Returns:
            ``fused`` with ``pano_inst`` relabelled to track ids (0: not reported) and ``tracks``
            (``track_predictions``: the fused instances given an id, in the fusion's order).
        """
        emb = queries.detach().float().cpu().numpy()
        pano_inst = fused['pano_inst'].cpu().numpy()
        present = np.unique(pano_inst[pano_inst > 0])
        frame, values = instances_from_panoptic(
            fused['pano_sem'].cpu().numpy(),
            pano_inst,
            torch.as_tensor(pose).numpy(),
            sequence_start,
            embeddings={int(v): emb[int(v) - 1] for v in present},
        )
        ids = self.associate(frame)
        out = dict(
            fused,
            pano_inst=torch.as_tensor(relabel(pano_inst, values, ids), device=fused['pano_inst'].device),
        )
        # A fused instance (id = query + 1 before the relabelling) is a track where it got an id > 0.
        track_of = dict(zip(values.tolist(), ids.tolist()))
        query = fused['inst_query_idx']
        track_ids = torch.as_tensor([track_of.get(q + 1, 0) for q in query.tolist()], dtype=torch.long)
        keep = (track_ids > 0).nonzero().squeeze(1)
        rows = keep.to(query.device)
        out['tracks'] = track_predictions(
            track_ids[keep], fused['inst_scores'][rows], fused['inst_labels'][rows], fused['inst_boxes'][rows]
        )
        return out


def instances_from_panoptic(
    pano_sem: np.ndarray,
    pano_inst: np.ndarray,
    pose: np.ndarray,
    sequence_start: bool,
    embeddings: dict[int, np.ndarray] | None = None,
) -> tuple[AssocFrame, np.ndarray]:
    """One frame's panoptic prediction as an :class:`AssocFrame`.

    Args:
        pano_sem: (X, Y, Z) class per voxel.
        pano_inst: (X, Y, Z) instance id per voxel, <= 0: none (0 ours, -1 the official release).
        pose: (4, 4) grid-frame-to-global pose.
        sequence_start: first frame of a scene.
        embeddings: optional instance id -> (C,) embedding; every instance must have one.

    Returns:
        the frame (one instance per distinct positive id, class = the most frequent class of its
        voxels) and (K,) the ids of ``pano_inst`` each instance comes from.
    """
    if pano_sem.shape != pano_inst.shape or pano_sem.ndim != 3:
        raise ValueError(f'pano_sem {pano_sem.shape} and pano_inst {pano_inst.shape} must be equal (X, Y, Z)')
    values = np.unique(pano_inst[pano_inst > 0]).astype(np.int64)
    masks = pano_inst[None] == values[:, None, None, None]
    labels = np.array([np.bincount(pano_sem[m].astype(np.int64)).argmax() for m in masks], dtype=np.int64)
    embeds = None
    if embeddings is not None:
        missing = [int(v) for v in values if int(v) not in embeddings]
        if missing:
            raise KeyError(
                f'no embedding for the instance ids {missing[:10]} (embeddings for {sorted(embeddings)[:10]})'
            )
        embeds = (
            np.stack([np.asarray(embeddings[int(v)], np.float64) for v in values]) if len(values) else None
        )
        if embeds is None:
            embeds = np.zeros((0, 1))
    frame = AssocFrame(
        masks=masks, labels=labels, pose=pose, sequence_start=sequence_start, embeddings=embeds
    )
    return frame, values


def relabel(pano_inst: np.ndarray, values: np.ndarray, ids: np.ndarray, none_value: int = 0) -> np.ndarray:
    """``pano_inst`` with each instance id ``values[k]`` replaced by the track id ``ids[k]``.

    Voxels of an instance given id 0 (not reported) take ``none_value``; voxels without an
    instance keep their value. Returns a new array of ``pano_inst``'s dtype.
    """
    if values.shape != ids.shape:
        raise ValueError(f'values {values.shape} and ids {ids.shape} differ in shape')
    out = pano_inst.copy()
    for value, tid in zip(values.tolist(), ids.tolist()):
        out[pano_inst == value] = tid if tid > 0 else none_value
    return out
