"""Camera field-of-view test of SGE's Gaussians (the release's ``visibility.type: fov``).

A Gaussian is in the field of view when its centre projects into at least one camera image with a
depth above ``min_depth``; there is no occlusion test (release ``FoVOnlyVisibility`` /
``project_points_to_cameras``). The result gates the confidence update (out-of-FoV Gaussians keep
their confidence) and the FoV loss on fresh Gaussians.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from mmdet3d.registry import MODELS
from torch import Tensor, nn


def in_camera_fov(means: Tensor, grid2img: Tensor, img_hw: Sequence[int], min_depth: float = 1.0) -> Tensor:
    """Which centres project into >= 1 camera image in front of it.

    ``[u', v', z] = (grid2img @ [p, 1])[:3]``; in view iff ``z > min_depth`` and
    ``0 < u'/z < W`` and ``0 < v'/z < H`` (strict, as the release's ``-1 < 2u/W - 1 < 1``).

    Args:
        means: (P, 3) centres in metres, grid frame.
        grid2img: (N, 4, 4) grid-to-image-pixel projections of the N cameras (the augmented image
            the pixels refer to).
        img_hw: (H, W) image size in pixels that ``grid2img`` maps into.
        min_depth: metres; points at or nearer than this depth are out of view (official 1.0).

    Returns:
        (P,) bool.
    """
    if means.dim() != 2 or means.shape[-1] != 3:
        raise ValueError(f'means must be (P, 3), got {tuple(means.shape)}')
    if grid2img.dim() != 3 or grid2img.shape[-2:] != (4, 4):
        raise ValueError(f'grid2img must be (N, 4, 4), got {tuple(grid2img.shape)}')
    if len(img_hw) != 2:
        raise ValueError(f'img_hw must be (H, W), got {tuple(img_hw)}')
    height, width = (float(s) for s in img_hw)
    # At least float32 (the release upcasts half precision before projecting).
    dtype = torch.promote_types(means.dtype, torch.float32)
    pts = torch.cat([means.to(dtype), means.new_ones(means.shape[0], 1, dtype=dtype)], dim=-1)
    cam = torch.einsum('nij,pj->npi', grid2img.to(device=means.device, dtype=dtype), pts)  # (N, P, 4)
    depth = cam[..., 2]
    in_front = depth > min_depth
    # Divide only where the depth is valid so points behind / at the camera give no huge values.
    safe = torch.where(in_front, depth, torch.ones_like(depth))
    u, v = cam[..., 0] / safe, cam[..., 1] / safe
    inside = in_front & (u > 0) & (u < width) & (v > 0) & (v < height)
    return inside.any(dim=0)


@MODELS.register_module()
class LaGSCameraFoV(nn.Module):
    """:func:`in_camera_fov` as a configurable module (release ``visibility.type: fov``).

    Args:
        min_depth: metres; minimum camera depth of an in-view centre (official 1.0).
    """

    def __init__(self, min_depth: float = 1.0) -> None:
        super().__init__()
        self.min_depth = min_depth

    def forward(self, means: Tensor, grid2img: Tensor, img_hw: Sequence[int]) -> Tensor:
        """(P, 3) metres, (N, 4, 4), (H, W) -> (P,) bool."""
        return in_camera_fov(means, grid2img, img_hw, self.min_depth)
