"""Dense voxel cross-entropy on the voxel predictor's class logits (``LaGSVoxelCELoss``)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from mmdet3d.registry import MODELS
from torch import Tensor, nn


@MODELS.register_module()
class LaGSVoxelCELoss(nn.Module):
    """Softmax cross-entropy of per-voxel class logits against Occ3D labels, over the masked voxels.

    The loss is ``loss_weight * sum_v w_{y_v} CE_v / V`` over the V voxels inside ``mask`` whose
    label is not ``ignore_index``: each voxel's cross-entropy scaled by its label's class weight,
    divided by the voxel COUNT (not by the sum of weights). This is what the authors' release computes
    (mmdet's ``CrossEntropyLoss`` with ``avg_factor`` = number of voxels kept); the computation is
    delegated to that mmdet loss. A batch without such voxels gives a zero loss that keeps the graph.

    Args:
        num_classes (int): K, classes including free (nuScenes 18, Waymo 16).
        loss_weight (float): overall weight (release: 10).
        class_weight (Sequence[float] | None): K per-class weights (release: None on nuScenes, the
            Waymo list on Waymo); None = all 1.
        ignore_index (int): label excluded from the loss.
    """

    def __init__(
        self,
        num_classes: int = 18,
        loss_weight: float = 10.0,
        class_weight: Sequence[float] | None = None,
        ignore_index: int = 255,
    ) -> None:
        super().__init__()
        if class_weight is not None and len(class_weight) != num_classes:
            raise ValueError(f'class_weight has {len(class_weight)} values for num_classes={num_classes}')
        self.num_classes = num_classes
        self.ignore_index = ignore_index
        self.loss_weight = float(loss_weight)
        self.ce = MODELS.build(
            dict(
                type='mmdet.CrossEntropyLoss',
                use_sigmoid=False,
                loss_weight=float(loss_weight),
                class_weight=None if class_weight is None else [float(w) for w in class_weight],
                reduction='mean',
            )
        )

    def forward(self, logits: Tensor, labels: Tensor, mask: Tensor | None = None) -> Tensor:
        """Compute the loss.

        Args:
            logits (Tensor): (B, K, X, Y, Z) class logits (any float dtype; computed in >= float32).
            labels (Tensor): (B, X, Y, Z) long class labels in [0, K) or ``ignore_index``.
            mask (Tensor | None): (B, X, Y, Z) bool, voxels that count (Occ3D ``mask_camera``);
                None: every voxel.

        Returns:
            Tensor: scalar loss.
        """
        if logits.dim() != 5 or logits.shape[1] != self.num_classes:
            raise ValueError(f'logits must be (B, {self.num_classes}, X, Y, Z), got {tuple(logits.shape)}')
        grid = logits.shape[:1] + logits.shape[2:]
        if labels.shape != grid:
            raise ValueError(f'labels must be {tuple(grid)} like logits, got {tuple(labels.shape)}')
        if mask is not None and mask.shape != grid:
            raise ValueError(f'mask must be {tuple(grid)} like logits, got {tuple(mask.shape)}')
        target = labels.long()
        valid = target != self.ignore_index
        if mask is not None:
            valid = valid & mask.bool()
        bad = valid & ((target < 0) | (target >= self.num_classes))
        if bad.any():
            raise ValueError(
                f'labels hold values outside [0, {self.num_classes}): {target[bad].unique().tolist()}'
            )
        dtype = torch.promote_types(logits.dtype, torch.float32)  # bf16 log-softmax is too coarse
        if not valid.any():
            return logits.to(dtype).sum() * 0.0
        scores = logits.to(dtype).permute(0, 2, 3, 4, 1)[valid]  # (V, K)
        target = target[valid]
        return self.ce(scores, target, avg_factor=target.numel())
