"""Explicit per-track state of the tracker (stages 15-17).

mmengine's ``InstanceData`` would hold the same tensors, but it checks neither the per-field shapes
nor that the history / future buffers agree with the feature size, and it cannot build a fresh set
of detections with empty buffers; both matter for a state that is carried across frames, so the
fields are spelled out here as a typed dataclass.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from ._field_checks import TensorFields, size_of
from .panoptic_classes import NO_GT

BOX_DIMS = 9  # [x, y, z, l, w, h, yaw, vx, vy]: metres, radians, m/s
UNBORN_ID = -1  # id of a query that has not (yet) started a track

# field -> symbolic shape; Q = queries, C = embed dims, K = classes, H = history, F = future steps.
_SHAPES: dict[str, tuple[str, ...]] = {
    'query': ('Q', 'C'),
    'ref_points': ('Q', '3'),
    'boxes': ('Q', '9'),
    'cls_logits': ('Q', 'K'),
    'scores': ('Q',),
    'ids': ('Q',),
    'age': ('Q',),
    'misses': ('Q',),
    'gt_ids': ('Q',),
    'hist_query': ('Q', 'H', 'C'),
    'hist_ref_points': ('Q', 'H', '3'),
    'hist_boxes': ('Q', 'H', '9'),
    'hist_cls_logits': ('Q', 'H', 'K'),
    'hist_scores': ('Q', 'H'),
    'hist_valid': ('Q', 'H'),
    'future_motion': ('Q', 'F', '3'),
    'future_ref_points': ('Q', 'F', '3'),
    'future_boxes': ('Q', 'F', '9'),
    'future_valid': ('Q', 'F'),
}
_INT_FIELDS = ('ids', 'age', 'misses', 'gt_ids')
_BOOL_FIELDS = ('hist_valid', 'future_valid')


@dataclass(frozen=True)
class LaGSTrackInstances(TensorFields):
    """Per-query state of one sample's tracks and detections (all tensors share the first axis Q).

    Attributes:
        query: (Q, C) query features.
        ref_points: (Q, 3) reference points, normalised to [0, 1] over the occupancy grid range.
        boxes: (Q, 9) [x, y, z, l, w, h, yaw, vx, vy] in metres / radians / m/s (ego/LiDAR frame).
        cls_logits: (Q, K) class logits (sigmoid classification).
        scores: (Q,) max class probability.
        ids: (Q,) int64 track ids; ``-1`` = not (yet) born.
        age: (Q,) int64 frames since the query started a track (0 for a fresh detection).
        misses: (Q,) int64 consecutive frames without a score above the tracker's threshold (the
            release's ``disappear_time``).
        gt_ids: (Q,) int64 ground-truth instance id kept by the query during clip training; ``NO_GT``
            (0) = none.
        hist_query: (Q, H, C) past embeddings, oldest first; the last slot is the latest frame.
        hist_ref_points: (Q, H, 3) the decoder's reference points of those frames, normalised over the
            grid, moved into the current frame by the ego update.
        hist_boxes: (Q, H, 9) the boxes of those frames; their centres follow ``hist_ref_points``.
        hist_cls_logits: (Q, H, K) and hist_scores (Q, H): the decoder's class logits / scores of
            those frames.
        hist_valid: (Q, H) bool, which history slots hold a real past frame. Invalid slots hold
            don't-care values (never read).
        future_motion: (Q, F, 3) predicted xyz displacement (metres, in the frame that predicted it)
            of each of the next F frame steps; step 0 moves the track from this frame to the next.
        future_ref_points: (Q, F, 3) the predicted reference points of the next F frames (grid
            normalised, current frame); future_boxes (Q, F, 9) the boxes there.
        future_valid: (Q, F) bool, which predicted steps exist.
    """

    query: Tensor
    ref_points: Tensor
    boxes: Tensor
    cls_logits: Tensor
    scores: Tensor
    ids: Tensor
    age: Tensor
    misses: Tensor
    gt_ids: Tensor
    hist_query: Tensor
    hist_ref_points: Tensor
    hist_boxes: Tensor
    hist_cls_logits: Tensor
    hist_scores: Tensor
    hist_valid: Tensor
    future_motion: Tensor
    future_ref_points: Tensor
    future_boxes: Tensor
    future_valid: Tensor

    _SHAPES = _SHAPES
    _FIXED_SIZES = {'3': 3, '9': BOX_DIMS}
    _INT_FIELDS = _INT_FIELDS
    _BOOL_FIELDS = _BOOL_FIELDS

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_detections(
        cls,
        query: Tensor,
        ref_points: Tensor,
        boxes: Tensor,
        cls_logits: Tensor,
        num_history: int = 3,
        num_future: int = 8,
    ) -> LaGSTrackInstances:
        """Fresh detections: no id, age 0, empty history and future buffers.

        Args:
            query: (Q, C); ref_points (Q, 3) in [0, 1]; boxes (Q, 9) metric; cls_logits (Q, K).
            num_history: H slots of the history buffer (PF-Track: 3).
            num_future: F predicted steps (PF-Track: 8).
        """
        if query.dim() != 2:
            raise ValueError(f'query must be (Q, C), got {tuple(query.shape)}')
        num, chans = query.shape
        dev = query.device
        idx = dict(dtype=torch.int64, device=dev)
        num_classes = cls_logits.shape[-1]
        return cls(
            query=query,
            ref_points=ref_points,
            boxes=boxes,
            cls_logits=cls_logits,
            scores=cls_logits.sigmoid().amax(-1) if cls_logits.shape[-1] > 0 else cls_logits.new_zeros(num),
            ids=torch.full((num,), UNBORN_ID, **idx),
            age=torch.zeros(num, **idx),
            misses=torch.zeros(num, **idx),
            gt_ids=torch.full((num,), NO_GT, **idx),
            hist_query=query.new_zeros(num, num_history, chans),
            hist_ref_points=ref_points.new_zeros(num, num_history, 3),
            hist_boxes=boxes.new_zeros(num, num_history, BOX_DIMS),
            hist_cls_logits=cls_logits.new_zeros(num, num_history, num_classes),
            hist_scores=cls_logits.new_zeros(num, num_history),
            hist_valid=torch.zeros(num, num_history, dtype=torch.bool, device=dev),
            future_motion=boxes.new_zeros(num, num_future, 3),
            future_ref_points=ref_points.new_zeros(num, num_future, 3),
            future_boxes=boxes.new_zeros(num, num_future, BOX_DIMS),
            future_valid=torch.zeros(num, num_future, dtype=torch.bool, device=dev),
        )

    @classmethod
    def empty(
        cls,
        embed_dims: int,
        num_classes: int,
        num_history: int = 3,
        num_future: int = 8,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> LaGSTrackInstances:
        """A set of zero queries with the given sizes."""
        f = dict(dtype=dtype, device=device)
        return cls.from_detections(
            torch.zeros(0, embed_dims, **f),
            torch.zeros(0, 3, **f),
            torch.zeros(0, BOX_DIMS, **f),
            torch.zeros(0, num_classes, **f),
            num_history,
            num_future,
        )

    # ------------------------------------------------------------------ sizes
    # (len, device, fields, replace, detach and to: TensorFields)
    embed_dims = size_of(_SHAPES, 'C')
    num_classes = size_of(_SHAPES, 'K')
    num_history = size_of(_SHAPES, 'H')
    num_future = size_of(_SHAPES, 'F')

    # ------------------------------------------------------------------ operations
    def __getitem__(self, index: Tensor | slice | int | Sequence[int]) -> LaGSTrackInstances:
        """Selects queries by a (Q,) bool mask, int64 indices, a slice or an int (kept as a 1-row set)."""
        if isinstance(index, int):
            index = slice(index, index + 1 if index != -1 else None)
        elif isinstance(index, Tensor):
            if index.dtype == torch.bool and index.shape != (len(self),):
                raise IndexError(f'bool index must have shape ({len(self)},), got {tuple(index.shape)}')
            if index.dtype != torch.bool and index.dim() != 1:
                raise IndexError(f'integer index must be 1-D, got shape {tuple(index.shape)}')
            index = index.to(self.device)
        elif not isinstance(index, slice):
            index = torch.as_tensor(index, dtype=torch.int64, device=self.device)
        return LaGSTrackInstances(**{k: v[index] for k, v in self.fields().items()})

    @staticmethod
    def cat(parts: Sequence[LaGSTrackInstances]) -> LaGSTrackInstances:
        """Concatenates sets with equal C, K, H, F along the query axis (order kept)."""
        if len(parts) == 0:
            raise ValueError('LaGSTrackInstances.cat needs at least one set')
        first = parts[0]
        for i, p in enumerate(parts[1:], 1):
            sizes = (p.embed_dims, p.num_classes, p.num_history, p.num_future)
            ref = (first.embed_dims, first.num_classes, first.num_history, first.num_future)
            if sizes != ref:
                raise ValueError(
                    f'LaGSTrackInstances.cat: part {i} has (C, K, H, F) = {sizes}, part 0 has {ref}'
                )
        return LaGSTrackInstances(**{k: torch.cat([getattr(p, k) for p in parts], 0) for k in _SHAPES})

    def clone(self) -> LaGSTrackInstances:
        """A copy with its own storage."""
        return LaGSTrackInstances(**{k: v.clone() for k, v in self.fields().items()})

    def push_history(self, current: LaGSTrackInstances) -> LaGSTrackInstances:
        """The history buffers rolled by one frame, ``current``'s query, reference point, box, logits and
        score in the newest slot (marked valid), the oldest dropped (PF-Track's ``frame_shift``).

        Args:
            current: the same Q queries as decoded this frame (the head's outputs).
        """
        if len(current) != len(self):
            raise ValueError(f'push_history: {len(current)} current queries for {len(self)} tracks')

        def roll(buf: Tensor, new: Tensor) -> Tensor:
            return torch.cat([buf[:, 1:], new[:, None].to(buf)], 1)

        return self.replace(
            hist_query=roll(self.hist_query, current.query),
            hist_ref_points=roll(self.hist_ref_points, current.ref_points),
            hist_boxes=roll(self.hist_boxes, current.boxes),
            hist_cls_logits=roll(self.hist_cls_logits, current.cls_logits),
            hist_scores=roll(self.hist_scores, current.scores),
            hist_valid=roll(self.hist_valid, torch.ones_like(self.hist_valid[:, 0])),
        )
