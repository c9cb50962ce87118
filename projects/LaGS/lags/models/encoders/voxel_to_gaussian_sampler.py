"""Voxel-to-Gaussian sampling (stage 5): turn a dense voxel volume into a sparse point set."""

from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor

from ...structures import GridSpec

SAMPLE_MODES = ('multinomial', 'topk')


def voxel_centres(flat_index: Tensor, grid_shape: Sequence[int], occ_range: Sequence[float]) -> Tensor:
    """Metric centres of voxels given by flat indices into a (X, Y, Z) grid.

    Args:
        flat_index (Tensor): (...) long, ``i * Y * Z + j * Z + k``.
        grid_shape (Sequence[int]): (X, Y, Z).
        occ_range (Sequence[float]): (x_min, y_min, z_min, x_max, y_max, z_max) metres covered by the grid.

    Returns:
        Tensor: (..., 3) float32 metres, ``min + (index + 0.5) * (max - min) / shape``.
    """
    nx, ny, nz = (int(s) for s in grid_shape)
    ijk = torch.stack([flat_index // (ny * nz), (flat_index // nz) % ny, flat_index % nz], dim=-1)
    lo = torch.tensor(occ_range[:3], dtype=torch.float32, device=flat_index.device)
    size = (torch.tensor(occ_range[3:], dtype=torch.float32, device=flat_index.device) - lo) / torch.tensor(
        [nx, ny, nz], dtype=torch.float32, device=flat_index.device
    )
    return lo + (ijk.float() + 0.5) * size


@MODELS.register_module()
class VoxelToGaussianSampler(BaseModule):
    """Sample ``num_points`` distinct voxels of a volume as initial latent Gaussians.

    1. priority = L2 norm over channels of the detached features;
    2. 3D max-pool (kernel = stride = ``pool_kernel``), keeping the argmax voxel of every cell, so at
       most one voxel per cell can be chosen (spatial redundancy suppressed);
    3. sample ``num_points`` cells without replacement with probability proportional to the pooled
       priority (``torch.multinomial``), or take the top-k cells when ``mode`` is 'topk';
    4. map every sampled cell back to its argmax voxel and gather its features and centre.

    Cells with zero priority have zero probability; when fewer than ``num_points`` cells have a
    positive priority, all of those are taken and the rest are drawn uniformly from the zero-priority
    cells. When the pooled grid has fewer cells than ``num_points`` in total, all cells are returned
    (the point count is then the number of cells). Randomness uses ``generator`` when given; else, in
    eval mode with ``test_seed`` set, a generator seeded with it at every call (so inference does not
    depend on what else drew from the global generator: ``tools/test.py`` and the online inferencer
    then sample the same voxels); else torch's global generator.

    Args:
        num_points (int): k_s (paper: 8192 fine from V0, 512 coarse from V2).
        pool_kernel (int): n, kernel and stride of the max-pool (paper: 2).
        grid (GridSpec | Mapping): the voxel grid; the sampled volume (any pyramid level) covers
            its range, so a voxel's centre is ``min + (index + 0.5) * size / volume shape``.
        train_mode (str): 'multinomial' (paper) or 'topk' while training.
        test_mode (str): the same choice in eval mode ('topk' for deterministic inference).
        test_seed (int | None): seed of the eval-mode draws (see above); None: the global generator.
    """

    def __init__(
        self,
        grid: GridSpec | Mapping,
        num_points: int = 8192,
        pool_kernel: int = 2,
        train_mode: str = 'multinomial',
        test_mode: str = 'multinomial',
        test_seed: int | None = None,
        init_cfg: dict | None = None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        for name, mode in (('train_mode', train_mode), ('test_mode', test_mode)):
            if mode not in SAMPLE_MODES:
                raise ValueError(f'{name}={mode!r} is not one of {SAMPLE_MODES}')
        if num_points < 1 or pool_kernel < 1:
            raise ValueError(f'num_points ({num_points}) and pool_kernel ({pool_kernel}) must be >= 1')
        self.num_points = num_points
        self.pool_kernel = pool_kernel
        self.grid = GridSpec.coerce(grid)
        self.train_mode = train_mode
        self.test_mode = test_mode
        self.test_seed = None if test_seed is None else int(test_seed)

    def candidates(self, volume: Tensor) -> tuple[Tensor, Tensor]:
        """Pooled priorities and their argmax voxels.

        Args:
            volume (Tensor): (B, C, X, Y, Z).

        Returns:
            tuple[Tensor, Tensor]: ``priority`` (B, M) float and ``voxel_index`` (B, M) long flat
            indices into X * Y * Z, M = number of pooled cells.
        """
        with torch.no_grad():
            prio = volume.detach().float().norm(dim=1, keepdim=True)  # (B, 1, X, Y, Z)
            pooled, index = F.max_pool3d(
                prio, self.pool_kernel, self.pool_kernel, ceil_mode=True, return_indices=True
            )
        return pooled.flatten(1), index.flatten(1)

    def _choose(self, prio: Tensor, k: int, mode: str, generator: torch.Generator | None) -> Tensor:
        """(M,) priorities -> (k,) distinct cell indices."""
        if mode == 'topk':
            return prio.topk(k, sorted=True).indices
        positive = prio > 0
        num_pos = int(positive.sum())
        if num_pos >= k:
            return torch.multinomial(prio, k, replacement=False, generator=generator)
        chosen = [positive.nonzero().squeeze(1)]
        zero_cells = (~positive).nonzero().squeeze(1)
        fill = torch.randperm(zero_cells.numel(), generator=generator, device=prio.device)[: k - num_pos]
        chosen.append(zero_cells[fill])
        return torch.cat(chosen)

    def forward(self, volume: Tensor, generator: torch.Generator | None = None) -> dict[str, Tensor]:
        """Sample points.

        Args:
            volume (Tensor): (B, C, X, Y, Z) voxel features of one pyramid level.
            generator (torch.Generator | None): source of randomness (on the volume's device).

        Returns:
            dict[str, Tensor]: ``feats`` (B, K, C) gathered features (differentiable w.r.t. ``volume``),
            ``coords`` (B, K, 3) voxel centres in metres, ``voxel_index`` (B, K) long flat indices,
            with K = min(num_points, number of pooled cells).
        """
        if volume.dim() != 5:
            raise ValueError(f'volume must be (B, C, X, Y, Z), got shape {tuple(volume.shape)}')
        prio, cell_voxel = self.candidates(volume)
        k = min(self.num_points, prio.shape[1])
        mode = self.train_mode if self.training else self.test_mode
        if generator is None and not self.training and self.test_seed is not None and mode != 'topk':
            generator = torch.Generator(device=volume.device).manual_seed(self.test_seed)
        chosen = torch.stack([self._choose(prio[b], k, mode, generator) for b in range(prio.shape[0])])
        voxel_index = cell_voxel.gather(1, chosen)
        b, c = volume.shape[:2]
        feats = volume.flatten(2).gather(2, voxel_index.unsqueeze(1).expand(b, c, k)).transpose(1, 2)
        coords = voxel_centres(voxel_index, volume.shape[2:], self.grid.range)
        return dict(feats=feats, coords=coords, voxel_index=voxel_index)
