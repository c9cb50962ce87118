"""Gaussian feature splatting (stage 12): the module wrapper of ``lags.ops.gaussian_splat``."""

from collections.abc import Sequence

import torch
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor

from lags import ops
from lags.ops.cpu_kernels import resolve_backend

from ..layers.defaults import OCC3D_RANGE, OCC3D_VOXEL_SIZE


@MODELS.register_module()
class GaussianSplatter(BaseModule):
    """Splat Gaussians with features into the voxel grid, eqs. (1)-(2) of the paper.

    Holds the grid geometry and the Mahalanobis cutoff. The splat runs in at least float32 even under
    autocast: exponentials of squared Mahalanobis distances lose too much in bf16.

    Args:
        occ_range (Sequence[float]): (x_min, y_min, z_min, x_max, y_max, z_max) metres.
        voxel_size (Sequence[float]): (3,) metres (paper: 0.4).
        cutoff (float): Mahalanobis truncation radius (paper: 3).
        backend (str, optional): engine of the splat: ``'auto'`` (fused CPU kernel on CPU, chunked
            PyTorch elsewhere), ``'cpp'`` or ``'torch'``; None (default) reads the
            ``LAGS_SPLAT_BACKEND`` environment variable. All give the same result (docs/ops.md).
    """

    def __init__(
        self,
        occ_range: Sequence[float] = OCC3D_RANGE,
        voxel_size: Sequence[float] = OCC3D_VOXEL_SIZE,
        cutoff: float = 3.0,
        backend: str | None = None,
        init_cfg: dict | None = None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        if backend is not None:
            resolve_backend(backend)  # a typo fails when the model is built, not at the first splat
        self.backend = backend
        if len(occ_range) != 6 or len(voxel_size) != 3:
            raise ValueError(f'occ_range needs 6 values and voxel_size 3, got {occ_range} and {voxel_size}')
        shape = [round((occ_range[i + 3] - occ_range[i]) / voxel_size[i]) for i in range(3)]
        for i in range(3):
            if abs(shape[i] * voxel_size[i] - (occ_range[i + 3] - occ_range[i])) > 1e-4 or shape[i] < 1:
                raise ValueError(
                    f'occ_range {occ_range} is not a whole number of voxels of size {voxel_size}'
                )
        self.grid_shape = tuple(shape)
        self.cutoff = float(cutoff)
        self.register_buffer('grid_min', torch.tensor(occ_range[:3], dtype=torch.float32), persistent=False)
        self.register_buffer('voxel_size', torch.tensor(voxel_size, dtype=torch.float32), persistent=False)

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
            tuple[Tensor, Tensor]: ``occ`` (B, X, Y, Z) and ``feat`` (B, C, X, Y, Z).
        """
        dtype = torch.promote_types(means.dtype, torch.float32)
        with torch.autocast(device_type=means.device.type, enabled=False):
            return ops.gaussian_splat(
                means.to(dtype),
                scales.to(dtype),
                rotations.to(dtype),
                opacities.to(dtype),
                features.to(dtype),
                self.grid_min.to(dtype),
                self.voxel_size.to(dtype),
                self.grid_shape,
                cutoff=self.cutoff,
                backend=self.backend,
            )
