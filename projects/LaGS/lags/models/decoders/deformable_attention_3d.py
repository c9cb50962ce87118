"""3D deformable cross-attention from queries to a voxel volume (decoder stage 14).

mmcv ships only 2D (multi-scale) deformable attention (``MultiScaleDeformableAttention``), so the
3D variant the LaGS decoder needs is written here in pure PyTorch: every query predicts, per head,
``num_points`` 3D offsets around its reference point and softmax weights over them, samples the
volume trilinearly with :func:`torch.nn.functional.grid_sample` on the 5D tensor, and sums.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor, nn


@MODELS.register_module()
class LaGSDeformableAttention3D(BaseModule):
    """Deformable attention of queries to one voxel volume ``(B, C, X, Y, Z)``.

    Sampling location of point ``p`` of head ``h`` for a query with reference point ``r`` (normalised
    to [0, 1] over the grid, order x, y, z) is ``r + offset_hp / (X, Y, Z)``: offsets are predicted in
    voxel units. Locations outside the volume read zeros.

    The value projection has no bias and is applied *after* sampling: trilinear interpolation is
    linear, so projecting the sampled vectors equals sampling a projected volume, but costs
    ``Q * heads * points`` projections instead of ``X * Y * Z`` (640k at the paper's grid).

    Args:
        embed_dims: C of queries and of the volume.
        num_heads: attention heads (paper: 8).
        num_points: sampling points per head (paper: 4).
        init_offset_scale: initial offset radius in voxels of the point ``p`` (times ``p + 1``).
        dropout: dropout on the output.
        offset_unit: voxels per predicted offset unit (1.0; the released LaGS model: 0.5, its offsets are
            divided by the volume size in [-1, 1] grid space, i.e. one unit is half a voxel).
        value_proj_bias: give the value projection a bias. A bias does not commute with the zero padding
            of samples outside the volume, so the volume is then projected *before* sampling (as the
            released model's 1x1x1 Conv3d ``value_proj`` does).
    """

    def __init__(
        self,
        embed_dims: int = 256,
        num_heads: int = 8,
        num_points: int = 4,
        init_offset_scale: float = 1.0,
        dropout: float = 0.0,
        offset_unit: float = 1.0,
        value_proj_bias: bool = False,
        init_cfg: dict | None = None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        if offset_unit <= 0:
            raise ValueError(f'offset_unit must be > 0, got {offset_unit}')
        if embed_dims % num_heads != 0:
            raise ValueError(f'embed_dims ({embed_dims}) must be divisible by num_heads ({num_heads})')
        self.embed_dims = embed_dims
        self.num_heads = num_heads
        self.num_points = num_points
        self.init_offset_scale = init_offset_scale
        self.offset_unit = offset_unit
        self.project_before_sampling = value_proj_bias
        self.sampling_offsets = nn.Linear(embed_dims, num_heads * num_points * 3)
        self.attention_weights = nn.Linear(embed_dims, num_heads * num_points)
        self.value_proj = nn.Linear(embed_dims, embed_dims, bias=value_proj_bias)
        self.output_proj = nn.Linear(embed_dims, embed_dims)
        self.dropout = nn.Dropout(dropout)
        self._reset_offsets()

    def _reset_offsets(self) -> None:
        # Heads start looking in different directions, spread over the sphere (golden-angle spiral),
        # at growing radii per point, as Deformable DETR does in 2D.
        nn.init.zeros_(self.sampling_offsets.weight)
        h = torch.arange(self.num_heads, dtype=torch.float64)
        cos_polar = 1.0 - 2.0 * (h + 0.5) / self.num_heads
        sin_polar = (1.0 - cos_polar**2).sqrt()
        azimuth = h * math.pi * (3.0 - math.sqrt(5.0))
        dirs = torch.stack([sin_polar * azimuth.cos(), sin_polar * azimuth.sin(), cos_polar], dim=-1)
        radii = self.init_offset_scale * torch.arange(1, self.num_points + 1, dtype=torch.float64)
        bias = dirs[:, None, :] * radii[None, :, None]  # [heads, points, 3]
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(bias.flatten().to(self.sampling_offsets.bias.dtype))
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)

    def forward(
        self,
        query: Tensor,
        reference_points: Tensor,
        volume: Tensor,
        query_pos: Tensor | None = None,
    ) -> Tensor:
        """Attends each query to the volume around its reference point.

        Args:
            query: (B, Q, C) query features.
            reference_points: (B, Q, 3) reference points, (x, y, z) normalised to [0, 1] over the grid.
            volume: (B, C, X, Y, Z) voxel features.
            query_pos: optional (B, Q, C) positional embedding added to the query for offsets/weights.

        Returns:
            (B, Q, C) attended features (no residual added).
        """
        bsz, num_q, chans = query.shape
        if volume.dim() != 5 or volume.shape[0] != bsz or volume.shape[1] != chans:
            raise ValueError(f'volume must be (B={bsz}, C={chans}, X, Y, Z), got {tuple(volume.shape)}')
        if reference_points.shape != (bsz, num_q, 3):
            raise ValueError(
                f'reference_points must be (B={bsz}, Q={num_q}, 3), got {tuple(reference_points.shape)}'
            )
        heads, points, head_dims = self.num_heads, self.num_points, chans // self.num_heads
        q = query if query_pos is None else query + query_pos
        offsets = self.sampling_offsets(q).view(bsz, num_q, heads, points, 3)
        weights = self.attention_weights(q).view(bsz, num_q, heads, points).softmax(-1)
        grid_xyz = volume.new_tensor(volume.shape[2:])  # (X, Y, Z)
        # [B, Q, H, P, 3] in [0, 1]
        loc = reference_points[:, :, None, None, :] + offsets * self.offset_unit / grid_xyz
        # grid_sample on (B, C, D=X, H=Y, W=Z) takes its last grid axis as (w, h, d) = (z, y, x) in
        # [-1, 1]; with align_corners=False, -1 and 1 are the outer faces of the grid, like 0 and 1.
        grid = (loc.flip(-1) * 2.0 - 1.0).reshape(bsz, 1, num_q, heads * points, 3)
        if self.project_before_sampling:
            projected = torch.einsum('bcxyz,oc->boxyz', volume, self.value_proj.weight)
            projected = projected + self.value_proj.bias.view(1, chans, 1, 1, 1)
            # Each head samples its own channels at its own points: heads folded into the batch.
            per_head = projected.reshape(bsz * heads, head_dims, *volume.shape[2:])
            head_grid = grid.view(bsz, num_q, heads, points, 3).transpose(1, 2)
            head_grid = head_grid.reshape(bsz * heads, 1, num_q, points, 3)
            sampled = F.grid_sample(
                per_head, head_grid.to(volume.dtype), mode='bilinear', align_corners=False
            )
            values = sampled.view(bsz, heads, head_dims, num_q, points).permute(0, 3, 1, 4, 2)
        else:
            sampled = F.grid_sample(volume, grid.to(volume.dtype), mode='bilinear', align_corners=False)
            sampled = sampled.view(bsz, chans, num_q, heads, points)  # [B, C, Q, H, P]
            w_value = self.value_proj.weight.view(heads, head_dims, chans)
            values = torch.einsum('bcqhp,hdc->bqhpd', sampled, w_value)  # [B, Q, H, P, C/H]
        out = (values * weights[..., None]).sum(3).reshape(bsz, num_q, chans)
        return self.dropout(self.output_proj(out))
