"""Gaussian semantic loss: cross-entropy of the splatted class grid against Occ3D labels."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from mmdet3d.registry import MODELS
from torch import Tensor, nn


@MODELS.register_module()
class GaussianSemanticLoss(nn.Module):
    """Weighted cross-entropy on the voxel class distribution implied by the splatted Gaussians.

    The encoder splats each Gaussian's softmax class probabilities over the occupied classes with
    eq. (2), which gives ``semantic_probs`` = occupancy x the Gaussian-weighted class mixture.
    As in GaussianFormer-2, Gaussians only represent occupied space, so the free class gets
    probability ``1 - occupancy`` and the K probabilities of a voxel sum to one. The loss is
    ``loss_weight * sum_v w_{y_v} (-log p_v(y_v)) / sum_v w_{y_v}`` over visible voxels whose label
    is not ``ignore_index``; w is 1 except ``free_weight`` for the free class (the weighted mean of
    ``F.nll_loss``). A batch without such voxels gives a zero loss that keeps the graph.

    The authors' release differs in three options (all off by default): it supervises ALL voxels
    (``visible_only=False``: ``mask`` is not used), divides by the voxel count instead of the sum of
    weights (``normalize='count'``: ``sum_v w_{y_v} (-log p_v(y_v)) / V``) and clamps the
    probabilities to ``[eps, 1 - eps]`` (``clamp_max=True``); on Waymo it also sets one weight per
    class (``class_weight``).

    Args:
        num_classes (int): K, classes including free (nuScenes: 18).
        free_class (int | None): free label (nuScenes: 17), inserted as ``1 - occupancy``; None when
            ``semantic_probs`` already has all K classes.
        free_weight (float): class weight of free (paper: 0.25).
        loss_weight (float): overall weight (paper: 10).
        ignore_index (int): label excluded from the loss.
        eps (float): probability floor before the log.
        visible_only (bool): True: only voxels in ``mask`` count; False: every voxel (release).
        normalize (str): 'weight' (default): divide by the sum of the class weights of the voxels
            that count; 'count' (release): divide by their number.
        clamp_max (bool): also clamp the probabilities to ``1 - eps`` before the log (release).
        class_weight (Sequence[float] | None): K per-class weights, replacing ``free_weight``
            (release Waymo list); None: 1 for every class and ``free_weight`` for free.
    """

    def __init__(
        self,
        num_classes: int = 18,
        free_class: int | None = 17,
        free_weight: float = 0.25,
        loss_weight: float = 10.0,
        ignore_index: int = 255,
        eps: float = 1e-6,
        visible_only: bool = True,
        normalize: str = 'weight',
        clamp_max: bool = False,
        class_weight: Sequence[float] | None = None,
    ) -> None:
        super().__init__()
        if free_class is not None and not 0 <= free_class < num_classes:
            raise ValueError(f'free_class={free_class} is not a class in [0, {num_classes})')
        if normalize not in ('weight', 'count'):
            raise ValueError(f"normalize must be 'weight' or 'count', got {normalize!r}")
        if class_weight is not None and len(class_weight) != num_classes:
            raise ValueError(f'class_weight has {len(class_weight)} values for num_classes={num_classes}')
        self.num_classes = num_classes
        self.free_class = free_class
        self.loss_weight = float(loss_weight)
        self.ignore_index = ignore_index
        self.eps = float(eps)
        self.visible_only = bool(visible_only)
        self.normalize = normalize
        self.clamp_max = bool(clamp_max)
        if class_weight is not None:
            weight = torch.tensor([float(w) for w in class_weight])
        else:
            weight = torch.ones(num_classes)
            if free_class is not None:
                weight[free_class] = free_weight
        self.register_buffer('class_weight', weight, persistent=False)

    def class_probs(self, semantic_probs: Tensor, occupancy: Tensor) -> Tensor:
        """Full K-class distribution (B, K, X, Y, Z) from the splatted occupied-class grid."""
        if self.free_class is None:
            return semantic_probs
        free = (1.0 - occupancy).unsqueeze(1)
        return torch.cat(
            [semantic_probs[:, : self.free_class], free, semantic_probs[:, self.free_class :]], dim=1
        )

    def forward(
        self, semantic_probs: Tensor, occupancy: Tensor, labels: Tensor, mask: Tensor | None = None
    ) -> Tensor:
        """Compute the loss.

        Args:
            semantic_probs (Tensor): (B, K', X, Y, Z), K' = K - 1 with a free class, else K.
            occupancy (Tensor): (B, X, Y, Z) in [0, 1].
            labels (Tensor): (B, X, Y, Z) long class labels.
            mask (Tensor | None): (B, X, Y, Z) bool, voxels that count (Occ3D ``mask_camera``);
                not used (may be None) with ``visible_only=False``.

        Returns:
            Tensor: scalar loss.
        """
        expected = self.num_classes - (self.free_class is not None)
        if semantic_probs.dim() != 5 or semantic_probs.shape[1] != expected:
            raise ValueError(
                f'semantic_probs must be (B, {expected}, X, Y, Z), got {tuple(semantic_probs.shape)}'
            )
        grid = semantic_probs.shape[:1] + semantic_probs.shape[2:]
        if self.visible_only and mask is None:
            raise ValueError('mask is required with visible_only=True')
        for name, t in (('occupancy', occupancy), ('labels', labels), ('mask', mask)):
            if t is not None and t.shape != grid:
                raise ValueError(f'{name} must be {tuple(grid)} like semantic_probs, got {tuple(t.shape)}')
        dtype = torch.promote_types(semantic_probs.dtype, torch.float32)  # bf16 logs are too coarse
        probs = self.class_probs(semantic_probs.to(dtype), occupancy.to(dtype))
        valid = labels != self.ignore_index
        if self.visible_only:
            valid = valid & mask.bool()
        target = labels.long()
        bad = valid & ((target < 0) | (target >= self.num_classes))
        if bad.any():
            raise ValueError(
                f'labels hold values outside [0, {self.num_classes}): {target[bad].unique().tolist()}'
            )
        if not valid.any():
            return probs.sum() * 0.0
        p = probs.permute(0, 2, 3, 4, 1)[valid]  # (V, K)
        p = p.clamp(self.eps, 1.0 - self.eps) if self.clamp_max else p.clamp_min(self.eps)
        log_p = p.log()
        weight = self.class_weight.to(log_p)
        if self.normalize == 'weight':
            return self.loss_weight * F.nll_loss(log_p, target[valid], weight=weight)
        per_voxel = F.nll_loss(log_p, target[valid], weight=weight, reduction='none')
        return self.loss_weight * per_voxel.mean()
