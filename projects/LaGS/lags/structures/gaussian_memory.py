"""Persistent fine-Gaussian memory of SGE (the streaming successor of LaGS), one sample's state.

SGE keeps the decoded fine Gaussians of a frame, moves them into the next frame by the ego motion,
prunes them and decodes them again together with fresh queries. The state per Gaussian is its
last-layer transformer query and what the decoder made of it, plus the bookkeeping the confidence
and pruning rules read. A typed, shape-checked dataclass (like :class:`LaGSTrackInstances`) rather
than ``InstanceData`` because the state crosses frames and a wrong shape must fail where it is made.

No batch axis: SGE runs batch 1 per sample, like the tracking model.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from ._field_checks import TensorFields, size_of

#: id of a Gaussian that carries no instance id (the release's ``instance_ids = -1``).
NO_INSTANCE_ID = -1

# field -> symbolic shape; P = Gaussians, C = embed dims, K = classes.
_SHAPES: dict[str, tuple[str, ...]] = {
    'query': ('P', 'C'),
    'means': ('P', '3'),
    'scales': ('P', '3'),
    'rotations': ('P', '4'),
    'opacities': ('P',),
    'logits': ('P', 'K'),
    'age': ('P',),
    'confidence': ('P',),
    'ids': ('P',),
}
_INT_FIELDS = ('age', 'ids')
_FLOAT_FIELDS = tuple(name for name in _SHAPES if name not in _INT_FIELDS)
_FIXED_SIZES = {'3': 3, '4': 4}


@dataclass(frozen=True)
class LaGSGaussianMemory(TensorFields):
    """The temporal fine Gaussians of one sample (all fields share the first axis P).

    Attributes:
        query: (P, C) last-layer transformer output of each Gaussian's query.
        means: (P, 3) decoded centres in metres, in the grid (ego) frame of the frame they are in.
        scales: (P, 3) decoded standard deviations in metres.
        rotations: (P, 4) unit quaternions (w, x, y, z), grid frame.
        opacities: (P,) decoded opacities in [0, 1].
        logits: (P, K) semantic logits of the Gaussian classes.
        age: (P,) int64 number of frames the Gaussian has been carried (0 = sampled this frame).
        confidence: (P,) accumulated observation confidence in [0, 1] (0 for a fresh Gaussian).
        ids: (P,) int64 instance ids, ``NO_INSTANCE_ID`` (-1) = none.
    """

    query: Tensor
    means: Tensor
    scales: Tensor
    rotations: Tensor
    opacities: Tensor
    logits: Tensor
    age: Tensor
    confidence: Tensor
    ids: Tensor

    _SHAPES = _SHAPES
    _FIXED_SIZES = _FIXED_SIZES
    _INT_FIELDS = _INT_FIELDS
    _FLOAT_FIELDS = _FLOAT_FIELDS
    _SAME_DEVICE = True

    # ------------------------------------------------------------------ construction
    @classmethod
    def empty(
        cls,
        embed_dims: int,
        num_classes: int,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> LaGSGaussianMemory:
        """A memory with no Gaussians (a sequence start), C = ``embed_dims``, K = ``num_classes``."""
        f = dict(dtype=dtype, device=device)
        i = dict(dtype=torch.int64, device=device)
        return cls(
            query=torch.zeros(0, embed_dims, **f),
            means=torch.zeros(0, 3, **f),
            scales=torch.zeros(0, 3, **f),
            rotations=torch.zeros(0, 4, **f),
            opacities=torch.zeros(0, **f),
            logits=torch.zeros(0, num_classes, **f),
            age=torch.zeros(0, **i),
            confidence=torch.zeros(0, **f),
            ids=torch.zeros(0, **i),
        )

    @classmethod
    def fresh(
        cls,
        query: Tensor,
        means: Tensor,
        scales: Tensor,
        rotations: Tensor,
        opacities: Tensor,
        logits: Tensor,
    ) -> LaGSGaussianMemory:
        """Newly decoded Gaussians: age 0, confidence 0, no instance id."""
        num = query.shape[0] if query.dim() > 0 else 0
        i = dict(dtype=torch.int64, device=query.device)
        return cls(
            query=query,
            means=means,
            scales=scales,
            rotations=rotations,
            opacities=opacities,
            logits=logits,
            age=torch.zeros(num, **i),
            confidence=opacities.new_zeros(num),
            ids=torch.full((num,), NO_INSTANCE_ID, **i),
        )

    # ------------------------------------------------------------------ sizes
    # (len, device, fields, replace, detach and to: TensorFields)
    embed_dims = size_of(_SHAPES, 'C')
    num_classes = size_of(_SHAPES, 'K')

    @property
    def dtype(self) -> torch.dtype:
        return self.query.dtype

    # ------------------------------------------------------------------ operations
    def index(self, sel: Tensor | slice | Sequence[int]) -> LaGSGaussianMemory:
        """Selects Gaussians by a (P,) bool mask, 1-D int64 indices (order kept) or a slice."""
        if isinstance(sel, Tensor):
            if sel.dtype == torch.bool:
                if sel.shape != (len(self),):
                    raise IndexError(f'bool selection must have shape ({len(self)},), got {tuple(sel.shape)}')
            elif sel.dim() != 1 or sel.is_floating_point():
                raise IndexError(f'index selection must be 1-D integer, got {sel.dtype} {tuple(sel.shape)}')
            sel = sel.to(self.device)
        elif not isinstance(sel, slice):
            sel = torch.as_tensor(sel, dtype=torch.int64, device=self.device)
            if sel.dim() != 1:
                raise IndexError(f'index selection must be 1-D, got shape {tuple(sel.shape)}')
        return LaGSGaussianMemory(**{k: v[sel] for k, v in self.fields().items()})

    @classmethod
    def cat(cls, others: Sequence[LaGSGaussianMemory]) -> LaGSGaussianMemory:
        """Concatenates memories with equal C and K along the Gaussian axis (order kept)."""
        if len(others) == 0:
            raise ValueError('LaGSGaussianMemory.cat needs at least one memory')
        ref = (others[0].embed_dims, others[0].num_classes)
        for i, m in enumerate(others[1:], 1):
            if (m.embed_dims, m.num_classes) != ref:
                raise ValueError(
                    f'LaGSGaussianMemory.cat: memory {i} has (C, K) = {(m.embed_dims, m.num_classes)}, '
                    f'memory 0 has {ref}'
                )
        return cls(**{k: torch.cat([getattr(m, k) for m in others], 0) for k in _SHAPES})
