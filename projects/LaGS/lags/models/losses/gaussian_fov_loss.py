"""SGE's FoV loss: fresh Gaussians outside every camera's field of view are pushed transparent."""

from __future__ import annotations

import torch
from mmdet3d.registry import MODELS
from torch import Tensor, nn


@MODELS.register_module()
class LaGSGaussianFoVLoss(nn.Module):
    """``loss_weight * mean(opacity * (1 - in_fov))`` over the given Gaussians (SGE).

    The release applies it to the *fresh* fine Gaussians of a frame only (the caller selects them):
    a Gaussian whose centre projects into no camera (``in_fov`` False, see
    ``lags.models.temporal.visibility.in_camera_fov``) has no image evidence, so its opacity is
    penalised; in-FoV Gaussians contribute 0 but still count in the mean.

    Args:
        loss_weight: weight of the loss (release: 0.1).
    """

    def __init__(self, loss_weight: float = 0.1) -> None:
        super().__init__()
        self.loss_weight = float(loss_weight)

    def forward(self, opacities: Tensor, in_fov: Tensor) -> Tensor:
        """Args:
            opacities: (P,) opacities in [0, 1] (any shape; ``in_fov`` must match it).
            in_fov: (P,) bool, True where the centre is inside at least one camera's FoV.

        Returns:
            Scalar loss; an exact 0 with a (zero) gradient when P = 0.
        """
        if tuple(in_fov.shape) != tuple(opacities.shape):
            raise ValueError(
                f'in_fov must have the shape of opacities {tuple(opacities.shape)}, got {tuple(in_fov.shape)}'
            )
        if in_fov.dtype != torch.bool:
            raise ValueError(f'in_fov must be a bool tensor, got {in_fov.dtype}')
        outside = (~in_fov).to(opacities.dtype)
        total = (opacities * outside).sum()
        return self.loss_weight * total / max(1, opacities.numel())
