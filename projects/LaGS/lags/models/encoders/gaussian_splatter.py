"""Gaussian feature splatting (stage 12): the module wrapper of ``lags.ops.gaussian_splat``."""

from collections.abc import Mapping

import torch
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor

from lags import ops
from lags.ops.cpu_kernels import resolve_backend

from ...structures import GridSpec


@MODELS.register_module()
class GaussianSplatter(BaseModule):
    """Splat Gaussians with features into the voxel grid, eqs. (1)-(2) of the paper.

    Holds the grid geometry and the Mahalanobis cutoff. The splat runs in at least float32 even under
    autocast: exponentials of squared Mahalanobis distances lose too much in bf16.

    Args:
        grid (GridSpec | Mapping): the voxel grid splatted into (range, voxel size, shape).
        cutoff (float): Mahalanobis truncation radius (paper: 3).
        backend (str, optional): engine of the splat: ``'auto'`` (fused CPU kernel on CPU, chunked
            PyTorch elsewhere), ``'cpp'`` or ``'torch'``; None (default) reads the
            ``LAGS_SPLAT_BACKEND`` environment variable. All give the same result (docs/ops.md).
    """

    def __init__(
        self,
        grid: GridSpec | Mapping,
        cutoff: float = 3.0,
        backend: str | None = None,
        init_cfg: dict | None = None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        if backend is not None:
            resolve_backend(backend)  # a typo fails when the model is built, not at the first splat
        self.backend = backend
        self.grid = GridSpec.coerce(grid)
        self.cutoff = float(cutoff)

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
            tuple[Tensor, Tensor]: ``occ`` (B, X, Y, Z) and ``feat`` (B, C, X, Y, Z), (X, Y, Z) =
            ``grid.shape``.
        """
        dtype = torch.promote_types(means.dtype, torch.float32)
        # Grid corner and voxel edges in float32, then cast to the compute dtype.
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
                cutoff=self.cutoff,
                backend=self.backend,
            )
