"""Gaussian feature splatting (stage 12): the module wrapper of ``lags.ops.gaussian_splat``."""

from collections.abc import Mapping

import torch
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor

from lags import ops
from lags.ops.cpu_kernels import resolve_backend
from lags.ops.gaussian_splat import (
    RELEASE_MIN_RADIUS,
    RELEASE_OPACITY_THRESHOLD,
    RELEASE_SCALE_MULTIPLIER,
    RELEASE_WEIGHT_EPS,
    check_options,
)

from ...structures import GridSpec


@MODELS.register_module()
class GaussianSplatter(BaseModule):
    """Splat Gaussians with features into the voxel grid, eqs. (1)-(2) of the paper.

    Holds the grid geometry and the options of ``lags.ops.gaussian_splat``; the defaults are the
    release's (``GaussianFeatureAggregator`` + ``vsplat3d``): every voxel of the cube of radius
    ``max(min_radius, ceil(scale_multiplier * s_max / voxel))`` around the centre voxel counts (no
    Mahalanobis cutoff), the feature average is 0 where the weight sum is <= ``weight_eps``, and
    Gaussians with opacity <= ``opacity_threshold`` are dropped. The splat runs in at least float32
    even under autocast: exponentials of squared Mahalanobis distances lose too much in bf16 (the
    release sums bf16 features in bf16 under its bf16-mixed precision; here they are upcast).

    Args:
        grid (GridSpec | Mapping): the voxel grid splatted into (range, voxel size, shape).
        cutoff (float, optional): None (release, paper configs): no Mahalanobis cutoff. A number:
            also drop the cube voxels beyond this Mahalanobis radius (faster; not the release).
        scale_multiplier (float): cube radius in sigmas (release: 3.0).
        min_radius (int): smallest cube radius in voxels (release: 1).
        weight_eps (float): gate of the feature average on the weight sum (release: 1e-8).
        opacity_threshold (float): Gaussians with opacity <= this are dropped (release: 0.0).
        backend (str, optional): engine of the splat: ``'auto'`` (fused CPU kernel on CPU, Triton
            on CUDA), ``'cpp'``, ``'torch'`` or ``'triton'``; None (default) reads the
            ``LAGS_SPLAT_BACKEND`` environment variable. All give the same result (docs/ops.md).
    """

    def __init__(
        self,
        grid: GridSpec | Mapping,
        cutoff: float | None = None,
        scale_multiplier: float = RELEASE_SCALE_MULTIPLIER,
        min_radius: int = RELEASE_MIN_RADIUS,
        weight_eps: float = RELEASE_WEIGHT_EPS,
        opacity_threshold: float = RELEASE_OPACITY_THRESHOLD,
        backend: str | None = None,
        init_cfg: dict | None = None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        if backend is not None:
            resolve_backend(backend)  # a typo fails when the model is built, not at the first splat
        self.backend = backend
        self.grid = GridSpec.coerce(grid)
        self.cutoff = None if cutoff is None else float(cutoff)
        self.options = dict(
            cutoff=self.cutoff,
            scale_multiplier=float(scale_multiplier),
            min_radius=min_radius,
            weight_eps=float(weight_eps),
            opacity_threshold=float(opacity_threshold),
        )
        check_options(**self.options)  # bad values fail when the model is built

    def forward(
        self, means: Tensor, scales: Tensor, rotations: Tensor, opacities: Tensor, features: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Splat.

        Args:
            means (Tensor): (B, G, 3) metres.
            scales (Tensor): (B, G, 3) standard deviations in metres.
            rotations (Tensor): (B, G, 4) quaternions (w, x, y, z).
            opacities (Tensor): (B, G).
            features (Tensor): (B, G, C).

        Returns:
            tuple[Tensor, Tensor]: ``occ`` (B, X, Y, Z) and ``feat`` (B, C, X, Y, Z) (the release's
            features times occupancy), (X, Y, Z) = ``grid.shape``.
        """
        dtype = torch.promote_types(means.dtype, torch.float32)
        # Grid corner and voxel edges in float32 (the release's buffers), then cast to the compute dtype.
        grid_min = self.grid.min_tensor(means.device, torch.float32).to(dtype)
        voxel_size = self.grid.voxel_size_tensor(means.device, torch.float32).to(dtype)
        with torch.autocast(device_type=means.device.type, enabled=False):
            return ops.gaussian_splat(
                means.to(dtype),
                scales.to(dtype),
                rotations.to(dtype),
                opacities.to(dtype),
                features.to(dtype),
                grid_min,
                voxel_size,
                self.grid.shape,
                backend=self.backend,
                **self.options,
            )
