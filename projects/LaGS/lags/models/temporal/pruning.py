"""Pruning of SGE's temporal Gaussian memory and the fresh-query refill count.

The release's ``pruning/hybrid`` sequence, applied after the ego-motion compensation:

1. range: keep centres inside ``keep_range`` (bounds inclusive; official: the voxel range plus a
   1 m margin, [-41, -41, -2, 41, 41, 6.4]);
2. confidence: keep if ``confidence >= min_confidence`` or ``opacity >= min_opacity`` or
   ``age < min_age``;
3. random top-k hybrid: if more than ``max_kept`` survive, draw ``max_kept`` without replacement
   with weights ``max(rank(opacity), rank(confidence))`` (ranks 0 .. n-1, clamped >= 1, raised to
   ``temperature``). Random at inference too, as in the release.

The ``max_kept = budget - min_fresh`` survivors (official 8192 - 2048 = 6144) are then refilled
with :func:`num_fresh` freshly sampled queries. The ablations' variants are options: a
deterministic top-k (``random_topk=False``, release ``topk_hybrid``), opacity-only thresholding and
sampling (``min_confidence=None``, ``topk_score='opacity'``, release ``pruning/opacity``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from mmdet3d.registry import MODELS
from torch import Tensor, nn

from ...structures.gaussian_memory import LaGSGaussianMemory

_TOPK_SCORES = ('hybrid', 'opacity', 'confidence')
_HYBRID_MODES = ('max', 'sum')


def num_fresh(num_kept: int, budget: int = 8192) -> int:
    """Fresh fine queries to sample beside ``num_kept`` temporal ones: ``max(budget - num_kept, 0)``."""
    if num_kept < 0 or budget < 0:
        raise ValueError(f'num_kept and budget must be >= 0, got {num_kept}, {budget}')
    return max(budget - num_kept, 0)


def rank(values: Tensor) -> Tensor:
    """(n,) -> (n,) float ranks 0 .. n-1 in ascending order (ties by position: a stable sort)."""
    order = torch.argsort(values, stable=True)
    ranks = torch.empty_like(order)
    ranks[order] = torch.arange(values.numel(), device=values.device)
    return ranks.to(values.dtype if values.is_floating_point() else torch.float32)


def hybrid_score(opacities: Tensor, confidence: Tensor, mode: str = 'max') -> Tensor:
    """Scale-free combination of the two signals' ranks (P,): ``max`` or ``sum`` of the ranks.

    ``max`` keeps a Gaussian that ranks high on either signal: visible now (opacity) or well
    established out of view (confidence).
    """
    if mode not in _HYBRID_MODES:
        raise ValueError(f'hybrid_mode must be one of {_HYBRID_MODES}, got {mode!r}')
    r_opa, r_conf = rank(opacities), rank(confidence)
    return torch.maximum(r_opa, r_conf) if mode == 'max' else r_opa + r_conf


@MODELS.register_module()
class LaGSGaussianPruning(nn.Module):
    """Range -> confidence -> top-k pruning of a :class:`LaGSGaussianMemory` (one sample).

    Args:
        keep_range: [x_min, y_min, z_min, x_max, y_max, z_max] metres kept (inclusive); ``None``
            skips the rule. Official [-41, -41, -2, 41, 41, 6.4].
        min_confidence: confidence threshold (official 0.01); ``None`` = the rule keeps on opacity
            (and age) only, the release's opacity pruning.
        min_opacity: opacity that keeps a Gaussian whatever its confidence (official 0.01); ``None``
            = not used.
        min_age: Gaussians younger than this (frames) are always kept (official 0).
        max_kept: the most Gaussians kept (official 8192 - 2048 = 6144); ``None`` = no cap.
        topk_score: what ranks the Gaussians for the cap: ``'hybrid'`` (official), ``'opacity'``
            or ``'confidence'`` (the raw value, clamped >= 0, as weight).
        hybrid_mode: ``'max'`` (official) or ``'sum'`` of the two ranks.
        random_topk: sample the cap without replacement, weighted (official True), instead of the
            deterministic top-k.
        temperature: exponent of the sampling weights (official 1).
    """

    voxel_min: Tensor
    voxel_max: Tensor

    def __init__(
        self,
        keep_range: Sequence[float] | None = (-41.0, -41.0, -2.0, 41.0, 41.0, 6.4),
        min_confidence: float | None = 0.01,
        min_opacity: float | None = 0.01,
        min_age: int = 0,
        max_kept: int | None = 6144,
        topk_score: str = 'hybrid',
        hybrid_mode: str = 'max',
        random_topk: bool = True,
        temperature: float = 1.0,
    ) -> None:
        super().__init__()
        if keep_range is not None:
            if len(keep_range) != 6:
                raise ValueError(
                    f'keep_range must be [x_min, y_min, z_min, x_max, y_max, z_max], got {keep_range}'
                )
            # Checked on the Python values: the model may be built on the meta device.
            if not all(float(lo) < float(hi) for lo, hi in zip(keep_range[:3], keep_range[3:])):
                raise ValueError(f'keep_range minima must be below the maxima, got {list(keep_range)}')
            bounds = torch.as_tensor(keep_range, dtype=torch.float32)
            self.register_buffer('voxel_min', bounds[:3].clone(), persistent=False)
            self.register_buffer('voxel_max', bounds[3:].clone(), persistent=False)
        if max_kept is not None and max_kept < 0:
            raise ValueError(f'max_kept must be >= 0, got {max_kept}')
        if topk_score not in _TOPK_SCORES:
            raise ValueError(f'topk_score must be one of {_TOPK_SCORES}, got {topk_score!r}')
        if hybrid_mode not in _HYBRID_MODES:
            raise ValueError(f'hybrid_mode must be one of {_HYBRID_MODES}, got {hybrid_mode!r}')
        if temperature <= 0:
            raise ValueError(f'temperature must be > 0, got {temperature}')
        self.use_range = keep_range is not None
        self.min_confidence = min_confidence
        self.min_opacity = min_opacity
        self.min_age = min_age
        self.max_kept = max_kept
        self.topk_score = topk_score
        self.hybrid_mode = hybrid_mode
        self.random_topk = random_topk
        self.temperature = temperature

    # ------------------------------------------------------------------ the three rules
    def range_mask(self, memory: LaGSGaussianMemory) -> Tensor:
        """(P,) bool: centre inside [voxel_min, voxel_max] (inclusive); all True without a range."""
        if not self.use_range:
            return torch.ones(len(memory), dtype=torch.bool, device=memory.device)
        lo = self.voxel_min.to(device=memory.device, dtype=memory.means.dtype)
        hi = self.voxel_max.to(device=memory.device, dtype=memory.means.dtype)
        return ((memory.means >= lo) & (memory.means <= hi)).all(dim=-1)

    def prune_range(self, memory: LaGSGaussianMemory) -> LaGSGaussianMemory:
        """Rule 1: drops Gaussians whose centre leaves the kept range."""
        return memory.index(self.range_mask(memory))

    def confidence_mask(self, memory: LaGSGaussianMemory) -> Tensor:
        """(P,) bool: ``conf >= min_confidence | opacity >= min_opacity | age < min_age``."""
        if self.min_confidence is None and self.min_opacity is None:
            return torch.ones(len(memory), dtype=torch.bool, device=memory.device)
        keep = memory.age < self.min_age
        if self.min_confidence is not None:
            keep = keep | (memory.confidence >= self.min_confidence)
        if self.min_opacity is not None:
            keep = keep | (memory.opacities >= self.min_opacity)
        return keep

    def prune_confidence(self, memory: LaGSGaussianMemory) -> LaGSGaussianMemory:
        """Rule 2: drops Gaussians neither confident, opaque nor protected by age."""
        return memory.index(self.confidence_mask(memory))

    def topk_weights(self, memory: LaGSGaussianMemory) -> Tensor:
        """(P,) non-negative sampling weights / scores of the cap."""
        if self.topk_score == 'hybrid':
            # Ranks are clamped >= 1 so even the lowest-ranked Gaussian can be drawn.
            score = hybrid_score(memory.opacities, memory.confidence, self.hybrid_mode).clamp(min=1.0)
        elif self.topk_score == 'opacity':
            score = memory.opacities.clamp(min=0.0)
        else:
            score = memory.confidence.clamp(min=0.0)
        return score**self.temperature

    def prune_topk(
        self, memory: LaGSGaussianMemory, generator: torch.Generator | None = None
    ) -> LaGSGaussianMemory:
        """Rule 3: keeps at most ``max_kept`` (weighted sampling without replacement, or top-k).

        The kept Gaussians come in the order they were drawn (release order).
        """
        if self.max_kept is None or len(memory) <= self.max_kept:
            return memory
        weights = self.topk_weights(memory)
        if self.random_topk:
            idx = torch.multinomial(weights.float(), self.max_kept, replacement=False, generator=generator)
        else:
            idx = torch.topk(weights, self.max_kept, largest=True).indices
        return memory.index(idx)

    def forward(
        self, memory: LaGSGaussianMemory, generator: torch.Generator | None = None
    ) -> LaGSGaussianMemory:
        """Args: memory (P Gaussians, current frame); generator for the random cap.

        Returns:
            The kept Gaussians, at most ``max_kept``.
        """
        memory = self.prune_range(memory)
        memory = self.prune_confidence(memory)
        return self.prune_topk(memory, generator)
