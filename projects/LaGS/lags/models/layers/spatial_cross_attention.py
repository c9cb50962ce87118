"""Spatial cross-attention from 3D points to multi-view image features (SCA, BEVFormer-style)."""

from collections.abc import Sequence

import torch
from mmcv.ops import MultiScaleDeformableAttention
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor

from ...ops.msda import install_msda_fallback


def project_to_cameras(
    points: Tensor, lidar2img: Tensor, img_shape: Sequence[int], eps: float = 1e-5
) -> tuple[Tensor, Tensor]:
    """Project ego-frame points into every camera.

    Args:
        points (Tensor): (B, P, 3) metres in the LiDAR/ego frame.
        lidar2img (Tensor): (B, N, 4, 4) maps homogeneous points to (u * d, v * d, d, 1) pixels of the
            (augmented) image.
        img_shape (Sequence[int]): (H_img, W_img) pixels, used to normalise u, v to [0, 1].
        eps (float): minimum depth in metres for a point to count as in front of a camera.

    Returns:
        tuple[Tensor, Tensor]: ``uv01`` (B, N, P, 2) normalised (u / W, v / H) and ``visible``
        (B, N, P) bool, true where the point is in front of the camera and inside the image.
    """
    if lidar2img.dim() != 4 or lidar2img.shape[-2:] != (4, 4) or lidar2img.shape[0] != points.shape[0]:
        raise ValueError(
            f'lidar2img must be (B, N, 4, 4) with B={points.shape[0]}, got {tuple(lidar2img.shape)}'
        )
    height, width = float(img_shape[0]), float(img_shape[1])
    with torch.autocast(device_type=points.device.type, enabled=False):
        homog = torch.cat([points.float(), points.new_ones(points.shape[:-1] + (1,)).float()], dim=-1)
        cam = torch.einsum('bnij,bpj->bnpi', lidar2img.float(), homog)
        depth = cam[..., 2]
        uv = cam[..., :2] / depth.clamp_min(eps).unsqueeze(-1)
        uv01 = uv / uv.new_tensor([width, height])
        visible = (depth > eps) & (uv01 >= 0).all(-1) & (uv01 <= 1).all(-1)
    return uv01, visible


def flatten_levels(img_feats: Sequence[Tensor]) -> tuple[Tensor, Tensor, Tensor]:
    """Flatten multi-view FPN levels into per-camera token sequences.

    Args:
        img_feats (Sequence[Tensor]): levels, each (B, N, C, H_l, W_l).

    Returns:
        tuple[Tensor, Tensor, Tensor]: ``value`` (B * N, sum_l H_l W_l, C), ``spatial_shapes``
        (L, 2) long (H_l, W_l), ``level_start_index`` (L,) long.
    """
    if len(img_feats) == 0:
        raise ValueError('img_feats is empty: at least one feature level is needed')
    b, n, c = img_feats[0].shape[:3]
    for lvl, feat in enumerate(img_feats):
        if feat.dim() != 5 or feat.shape[:3] != (b, n, c):
            raise ValueError(f'img_feats[{lvl}] must be (B={b}, N={n}, C={c}, H, W), got {tuple(feat.shape)}')
    value = torch.cat([f.flatten(3).permute(0, 1, 3, 2).reshape(b * n, -1, c) for f in img_feats], dim=1)
    shapes = torch.tensor([f.shape[-2:] for f in img_feats], dtype=torch.long, device=value.device)
    starts = torch.cat([shapes.new_zeros(1), (shapes[:, 0] * shapes[:, 1]).cumsum(0)[:-1]])
    return value, shapes, starts


@MODELS.register_module()
class LaGSSpatialCrossAttention(BaseModule):
    """Deformable cross-attention of 3D points into every camera, averaged over the cameras that see them.

    Each point is projected into all N cameras; mmcv's ``MultiScaleDeformableAttention`` (its CUDA
    kernel on GPU, ``multi_scale_deformable_attn_pytorch`` on CPU) samples ``num_points`` locations
    per head and level around the projection in that camera's features. As in BEVFormer's spatial
    cross-attention, the per-camera results are averaged over the cameras whose image contains the
    point; a point seen by no camera gets a zero update. All queries are evaluated in all cameras
    (batched as B * N) and masked afterwards, which keeps shapes static; BEVFormer instead gathers the
    hit queries per camera, which saves compute at the cost of data-dependent shapes.

    Args:
        embed_dims (int): C; image features must have C channels too.
        num_heads (int): heads (paper: 8).
        num_levels (int): image feature levels attended (paper, VoVNet: 1).
        num_points (int): sampling points per head and level (paper: 8).
        dropout (float): dropout on the attention output.
    """

    def __init__(
        self,
        embed_dims: int = 256,
        num_heads: int = 8,
        num_levels: int = 1,
        num_points: int = 8,
        dropout: float = 0.0,
        init_cfg: dict | None = None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        self.num_levels = num_levels
        install_msda_fallback()  # CUDA tensors without mmcv's CUDA ops: its PyTorch path, one warning
        self.attn = MultiScaleDeformableAttention(
            embed_dims=embed_dims,
            num_heads=num_heads,
            num_levels=num_levels,
            num_points=num_points,
            dropout=dropout,
            batch_first=True,
        )

    def forward(
        self,
        query: Tensor,
        query_pos: Tensor,
        points: Tensor,
        img_feats: Sequence[Tensor],
        lidar2img: Tensor,
        img_shape: Sequence[int],
    ) -> Tensor:
        """Cross-attend points to the cameras.

        Args:
            query (Tensor): (B, P, C) point features.
            query_pos (Tensor): (B, P, C) positional embedding (used for offsets and weights).
            points (Tensor): (B, P, 3) metres.
            img_feats (Sequence[Tensor]): ``num_levels`` levels, each (B, N, C, H_l, W_l).
            lidar2img (Tensor): (B, N, 4, 4).
            img_shape (Sequence[int]): (H_img, W_img).

        Returns:
            Tensor: (B, P, C) camera-averaged update (no residual added).
        """
        if len(img_feats) != self.num_levels:
            raise ValueError(f'expected {self.num_levels} image feature levels, got {len(img_feats)}')
        b, p, c = query.shape
        n = img_feats[0].shape[1]
        if lidar2img.shape[1] != n:
            raise ValueError(f'lidar2img has {lidar2img.shape[1]} cameras but img_feats have {n}')
        uv01, visible = project_to_cameras(points, lidar2img, img_shape)
        value, shapes, starts = flatten_levels(img_feats)
        ref = uv01.reshape(b * n, p, 1, 2).expand(-1, -1, self.num_levels, -1).to(query.dtype)
        out = self.attn(
            query=query.unsqueeze(1).expand(-1, n, -1, -1).reshape(b * n, p, c),
            value=value,
            identity=query.new_zeros(()),  # the caller adds the residual after camera averaging
            query_pos=query_pos.unsqueeze(1).expand(-1, n, -1, -1).reshape(b * n, p, c),
            reference_points=ref,
            spatial_shapes=shapes,
            level_start_index=starts,
        ).view(b, n, p, c)
        mask = visible.to(out.dtype).unsqueeze(-1)
        return (out * mask).sum(1) / mask.sum(1).clamp_min(1.0)
