"""``GridSpec``: the one description of the voxel grid that every stage of the model shares.

The detector builds it once from ``model.grid`` (``dict(range=..., voxel_size=..., frame=...)``) and
hands it to every sub-module that needs the grid (view transformer, encoder and its layers, decoder,
tracker, refiner), so that the range, voxel size and shape exist in exactly one place of a config.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import torch
from torch import Tensor

#: Frames the voxel grid can be defined in: the LiDAR frame (mmdet3d's box frame, the synthetic
#: world) or the ego frame (Occ3D-nuScenes' labels).
GRID_FRAMES = ('lidar', 'ego')

#: Relative tolerance of "the range is a whole number of voxels" (float rounding of 0.4 m steps).
WHOLE_VOXELS_RTOL = 1e-6


@dataclass(frozen=True)
class GridSpec:
    """Axis-aligned voxel grid.

    Attributes:
        range: (x_min, y_min, z_min, x_max, y_max, z_max) metres, in the grid frame.
        voxel_size: (3,) voxel edge lengths in metres.
        frame: ``'lidar'`` or ``'ego'``: the frame the grid, its labels and the GT boxes live in.
        shape: (X, Y, Z) voxel counts, derived from ``range`` and ``voxel_size``.
    """

    range: tuple[float, float, float, float, float, float]
    voxel_size: tuple[float, float, float]
    frame: str = 'lidar'

    def __post_init__(self) -> None:
        rng = tuple(float(v) for v in self.range)
        size = tuple(float(v) for v in self.voxel_size)
        if len(rng) != 6 or len(size) != 3:
            raise ValueError(
                'GridSpec: range needs 6 values (x_min, y_min, z_min, x_max, y_max, z_max) and '
                f'voxel_size 3, '
                f'got {self.range} and {self.voxel_size}'
            )
        if self.frame not in GRID_FRAMES:
            raise ValueError(f'GridSpec: frame {self.frame!r} is unknown; allowed: {GRID_FRAMES}')
        for axis in range(3):
            extent, edge = rng[axis + 3] - rng[axis], size[axis]
            count = extent / edge if edge > 0 else float('nan')
            if not (count >= 1 and math.isclose(count, round(count), rel_tol=WHOLE_VOXELS_RTOL)):
                raise ValueError(
                    f'GridSpec: range {rng} is not a whole, positive number of voxels of size {size} '
                    f'along {"xyz"[axis]} ({extent} m / {edge} m = {count})'
                )
        object.__setattr__(self, 'range', rng)
        object.__setattr__(self, 'voxel_size', size)

    @classmethod
    def coerce(cls, grid: GridSpec | Mapping) -> GridSpec:
        """A ``GridSpec`` from itself or a config dict with ``range``, ``voxel_size``, ``frame``."""
        if isinstance(grid, GridSpec):
            return grid
        if not isinstance(grid, Mapping):
            raise TypeError(f'grid must be a GridSpec or a dict(range=..., voxel_size=...), got {grid!r}')
        unknown = set(grid) - {'range', 'voxel_size', 'frame'}
        if unknown or not {'range', 'voxel_size'} <= set(grid):
            raise ValueError(
                f'grid config needs keys range and voxel_size (optional frame), got {sorted(grid)}'
            )
        return cls(tuple(grid['range']), tuple(grid['voxel_size']), grid.get('frame', 'lidar'))

    @property
    def shape(self) -> tuple[int, int, int]:
        """(X, Y, Z) number of voxels per axis."""
        return tuple(round((self.range[i + 3] - self.range[i]) / self.voxel_size[i]) for i in range(3))

    @property
    def min(self) -> tuple[float, float, float]:
        """(3,) lower corner in metres."""
        return self.range[:3]

    @property
    def max(self) -> tuple[float, float, float]:
        """(3,) upper corner in metres."""
        return self.range[3:]

    @property
    def size(self) -> tuple[float, float, float]:
        """(3,) extent in metres."""
        return tuple(self.range[i + 3] - self.range[i] for i in range(3))

    def min_tensor(self, device: torch.device | str | None = None, dtype=torch.float32) -> Tensor:
        """(3,) lower corner as a tensor (metres)."""
        return torch.tensor(self.min, dtype=dtype, device=device)

    def size_tensor(self, device: torch.device | str | None = None, dtype=torch.float32) -> Tensor:
        """(3,) extent as a tensor (metres); matches ``max - min`` computed in ``dtype``."""
        return torch.tensor(self.max, dtype=dtype, device=device) - torch.tensor(
            self.min, dtype=dtype, device=device
        )

    def voxel_size_tensor(self, device: torch.device | str | None = None, dtype=torch.float32) -> Tensor:
        """(3,) voxel edges as a tensor (metres)."""
        return torch.tensor(self.voxel_size, dtype=dtype, device=device)

    def normalise(self, points: Tensor) -> Tensor:
        """(..., 3) metres -> (..., 3) coordinates in [0, 1] over the grid (not clamped)."""
        lo = self.min_tensor(points.device, points.dtype)
        return (points - lo) / self.size_tensor(points.device, points.dtype)

    def denormalise(self, points01: Tensor) -> Tensor:
        """(..., 3) [0, 1] grid coordinates -> (..., 3) metres."""
        lo = self.min_tensor(points01.device, points01.dtype)
        return lo + points01 * self.size_tensor(points01.device, points01.dtype)

    def to_dict(self) -> dict:
        """The config form, ``dict(range=..., voxel_size=..., frame=...)``."""
        return dict(range=list(self.range), voxel_size=list(self.voxel_size), frame=self.frame)
