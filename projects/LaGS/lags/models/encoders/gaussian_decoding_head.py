"""Gaussian decoding (stage 11): latent point features -> Gaussian parameters."""

from collections.abc import Mapping, Sequence

import torch
from mmdet.models.layers import inverse_sigmoid
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor, nn

from ...structures import GridSpec


@MODELS.register_module()
class GaussianDecodingHead(BaseModule):
    """Decode each refined point (q_i, c_i) into a Gaussian.

    * centre: ``mu = min + (max - min) * sigmoid(delta + inverse_sigmoid(c01))``, so a zero offset
      keeps the voxel centre and the centre never leaves the grid range;
    * scale (standard deviations, metres): ``s_min + (s_max - s_min) * sigmoid(.)`` per axis;
    * rotation: unit quaternion (w, x, y, z), initialised to the identity;
    * opacity: ``sigmoid(.)``;
    * feature e_i (``feat_channels``) that the splat aggregates;
    * auxiliary semantic logits over ``num_sem_classes`` (the occupied classes; free space is
      ``1 - occupancy``, see :class:`GaussianSemanticLoss`).

    Args:
        grid (GridSpec | Mapping): the voxel grid whose range bounds the centres.
        embed_dims (int): C of the query.
        feat_channels (int): channels of e_i (paper: 256).
        num_sem_classes (int): semantic logits per Gaussian (nuScenes: 17 non-free classes).
        scale_range (Sequence[float]): (s_min, s_max) metres (paper: fine 0.1-1.5, coarse 1.0-3.0).
    """

    def __init__(
        self,
        grid: GridSpec | Mapping,
        embed_dims: int = 256,
        feat_channels: int = 256,
        num_sem_classes: int = 17,
        scale_range: Sequence[float] = (0.1, 1.5),
        init_cfg: dict | None = None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        if len(scale_range) != 2 or not 0 < scale_range[0] < scale_range[1]:
            raise ValueError(f'scale_range must be (s_min, s_max) with 0 < s_min < s_max, got {scale_range}')
        self.scale_range = (float(scale_range[0]), float(scale_range[1]))
        self.grid = GridSpec.coerce(grid)
        self.norm = nn.LayerNorm(embed_dims)
        self.offset = nn.Linear(embed_dims, 3)
        self.scale = nn.Linear(embed_dims, 3)
        self.rotation = nn.Linear(embed_dims, 4)
        self.opacity = nn.Linear(embed_dims, 1)
        self.feature = nn.Linear(embed_dims, feat_channels)
        self.semantic = nn.Linear(embed_dims, num_sem_classes)
        nn.init.zeros_(self.offset.weight)
        nn.init.zeros_(self.offset.bias)
        nn.init.zeros_(self.rotation.weight)
        self.rotation.bias.data = torch.tensor([1.0, 0.0, 0.0, 0.0])

    def forward(self, query: Tensor, coords: Tensor) -> dict[str, Tensor]:
        """Decode.

        Args:
            query (Tensor): (B, G, C) refined features.
            coords (Tensor): (B, G, 3) voxel-centre coordinates in metres.

        Returns:
            dict[str, Tensor]: ``means`` (B, G, 3) m, ``scales`` (B, G, 3) m, ``rotations`` (B, G, 4)
            unit (w, x, y, z), ``opacities`` (B, G), ``features`` (B, G, feat_channels),
            ``semantic_logits`` (B, G, num_sem_classes).
        """
        x = self.norm(query)
        # The range in float32, then cast to the dtype of ``coords`` (the float32 model's numbers).
        lo = self.grid.min_tensor(coords.device, torch.float32).to(coords)
        size = self.grid.size_tensor(coords.device, torch.float32).to(coords)
        c01 = ((coords - lo) / size).clamp(0.0, 1.0)
        means = lo + size * torch.sigmoid(self.offset(x).to(coords) + inverse_sigmoid(c01))
        s_min, s_max = self.scale_range
        scales = s_min + (s_max - s_min) * torch.sigmoid(self.scale(x))
        rotations = nn.functional.normalize(self.rotation(x), dim=-1)
        return dict(
            means=means,
            scales=scales,
            rotations=rotations,
            opacities=torch.sigmoid(self.opacity(x)).squeeze(-1),
            features=self.feature(x),
            semantic_logits=self.semantic(x),
        )
