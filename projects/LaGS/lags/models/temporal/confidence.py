"""Opacity-based confidence of SGE's Gaussians (the release's ``confidence.type: opacity``).

Confidence says how reliably a remembered Gaussian is known; it accumulates over frames with the
quality of each observation and never decays out of view, except for movable classes whose
Gaussians go stale because the ego-motion compensation does not follow object motion::

    obs = opacity / (1 + |centre| / depth_scale) * in_fov
    c   = (1 - global_decay_rate) * c                       (official: no global decay)
    c   = c + alpha * obs * (1 - c)
    c   = (1 - decay_rate) * c    where argmax(logits) is a movable class

Fresh Gaussians start at 0 (:meth:`LaGSGaussianMemory.fresh`).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from mmdet3d.registry import MODELS
from torch import Tensor, nn

from ...structures.gaussian_memory import LaGSGaussianMemory

#: Occ3D-nuScenes Gaussian class ids of the release's ``data.labels.occupancy.movable``: bicycle,
#: bus, car, construction_vehicle, motorcycle, pedestrian, trailer, truck.
NUSCENES_MOVABLE_CLASSES = (2, 3, 4, 5, 6, 7, 9, 10)
#: Occ3D-Waymo: vehicle, pedestrian, cyclist, bicycle, motorcycle.
WAYMO_MOVABLE_CLASSES = (1, 2, 4, 8, 9)


def _check_rate(name: str, value: float) -> None:
    if not 0.0 <= value <= 1.0:
        raise ValueError(f'{name} must be in [0, 1], got {value}')


@MODELS.register_module()
class LaGSOpacityConfidence(nn.Module):
    """Per-Gaussian confidence update from the decoded opacity, the range and the FoV.

    Args:
        alpha: update rate towards 1 per full-quality observation (official 0.8).
        decay_rate: per-frame multiplicative decay of movable-class Gaussians (official 0.1).
        depth_scale: metres; the range at which the observation quality halves (official 20).
        global_decay_rate: per-frame decay of every Gaussian, before the update (official 0).
        num_classes: K, the Gaussian semantic classes (free excluded; nuScenes 17, Waymo 15); no
            default: the encoder injects its own, so the two cannot disagree.
        movable_classes: class ids in [0, K) that decay (default: nuScenes).
    """

    is_dynamic_class: Tensor

    def __init__(
        self,
        num_classes: int,
        alpha: float = 0.8,
        decay_rate: float = 0.1,
        depth_scale: float = 20.0,
        global_decay_rate: float = 0.0,
        movable_classes: Sequence[int] = NUSCENES_MOVABLE_CLASSES,
    ) -> None:
        super().__init__()
        _check_rate('alpha', alpha)
        _check_rate('decay_rate', decay_rate)
        _check_rate('global_decay_rate', global_decay_rate)
        if depth_scale <= 0:
            raise ValueError(f'depth_scale must be > 0 metres, got {depth_scale}')
        bad = [c for c in movable_classes if not 0 <= c < num_classes]
        if bad:
            raise ValueError(f'movable_classes {bad} are not class ids in [0, {num_classes})')
        self.alpha = alpha
        self.decay_rate = decay_rate
        self.depth_scale = depth_scale
        self.global_decay_rate = global_decay_rate
        self.num_classes = num_classes
        is_dynamic = torch.zeros(num_classes, dtype=torch.bool)
        is_dynamic[list(movable_classes)] = True
        self.register_buffer('is_dynamic_class', is_dynamic, persistent=False)

    def observation_quality(self, memory: LaGSGaussianMemory, in_fov: Tensor) -> Tensor:
        """``opacity / (1 + |centre| / depth_scale) * in_fov`` (P,), in [0, 1]."""
        distance_factor = 1.0 / (1.0 + memory.means.norm(dim=-1) / self.depth_scale)
        return memory.opacities * distance_factor * in_fov.to(memory.opacities.dtype)

    def forward(self, memory: LaGSGaussianMemory, in_fov: Tensor) -> LaGSGaussianMemory:
        """Args: memory (P Gaussians, logits (P, K)); in_fov (P,) bool. Returns the updated memory."""
        if in_fov.shape != (len(memory),) or in_fov.dtype != torch.bool:
            raise ValueError(
                f'in_fov must be a ({len(memory)},) bool tensor, got {in_fov.dtype} {tuple(in_fov.shape)}'
            )
        if memory.num_classes != self.num_classes:
            raise ValueError(
                f'memory.logits has {memory.num_classes} classes, the confidence expects {self.num_classes}'
            )
        conf = memory.confidence
        if self.global_decay_rate > 0:
            conf = conf * (1.0 - self.global_decay_rate)
        conf = conf + self.alpha * self.observation_quality(memory, in_fov) * (1.0 - conf)
        if self.decay_rate > 0 and len(memory) > 0:
            movable = self.is_dynamic_class[memory.logits.detach().argmax(dim=-1)]
            conf = torch.where(movable, conf * (1.0 - self.decay_rate), conf)
        return memory.replace(confidence=conf)
