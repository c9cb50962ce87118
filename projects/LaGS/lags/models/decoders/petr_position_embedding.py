"""PETR-style 3D position embedding of multi-view image features (decoder stage 14).

Every feature pixel is lifted to a frustum of ``depth_num`` points (linear-increasing depth bins, as
in PETR), mapped into the ego/LiDAR frame with the inverse of ``lidar2img``, normalised over
``position_range``, and embedded by a 1x1-conv MLP, so that image keys carry 3D geometry that the
queries' 3D positional embeddings can match. mmdet/mmdet3d do not ship this embedding (it lives in
per-project code under licences we cannot copy), hence our own.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from mmdet.models.layers import inverse_sigmoid
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor, nn


@MODELS.register_module()
class LaGSPETRPositionEmbedding3D(BaseModule):
    """3D position embedding of image features from camera geometry.

    Args:
        embed_dims: output channels C.
        depth_num: depth bins per pixel (PETR: 64).
        depth_start: nearest bin depth in metres.
        depth_max: end of the bin range in metres (the lifting range of the paper, [1, 45] m); bin i
            lies at ``depth_start + (depth_max - depth_start) * i * (i + 1) / (D * (D + 1))``.
        position_range: (x_min, y_min, z_min, x_max, y_max, z_max) metres over which the lifted points
            are normalised to [0, 1]; points outside are clamped to the border before the MLP.
        eps: clamp margin of the normalised coordinates for the inverse sigmoid.
        pixel_offset: feature-cell position in cells that is lifted (0.5: the cell centre; the released
            LaGS model: 0.0, the cell's top-left corner).
        clamp_normalised: clamp the normalised points to [eps, 1 - eps] before the inverse sigmoid (the
            released model does not; its inverse sigmoid alone clamps numerator and denominator).
    """

    def __init__(
        self,
        embed_dims: int = 256,
        depth_num: int = 64,
        depth_start: float = 1.0,
        depth_max: float = 45.0,
        position_range: Sequence[float] = (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4),
        eps: float = 1e-5,
        pixel_offset: float = 0.5,
        clamp_normalised: bool = True,
        init_cfg: dict | None = None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        if len(position_range) != 6:
            raise ValueError(f'position_range must have 6 values (min xyz, max xyz), got {position_range}')
        if not 0 < depth_start < depth_max:
            raise ValueError(f'need 0 < depth_start ({depth_start}) < depth_max ({depth_max})')
        self.embed_dims = embed_dims
        self.depth_num = depth_num
        self.eps = eps
        self.pixel_offset = pixel_offset
        self.position_range = tuple(float(v) for v in position_range)
        self.clamp_normalised = clamp_normalised
        # Linear-increasing discretisation: bin i at start + (max - start) * i (i + 1) / (D (D + 1)).
        i = torch.arange(depth_num, dtype=torch.float32)
        depths = depth_start + (depth_max - depth_start) * i * (i + 1) / (depth_num * (depth_num + 1))
        self.register_buffer('depths', depths, persistent=False)
        self.depth_start = depth_start
        self.depth_span = depth_max - depth_start
        self.register_buffer(
            'range_min', torch.tensor(position_range[:3], dtype=torch.float32), persistent=False
        )
        self.register_buffer(
            'range_size',
            torch.tensor(position_range[3:], dtype=torch.float32) - torch.tensor(position_range[:3]),
            persistent=False,
        )
        self.encoder = nn.Sequential(
            nn.Conv2d(depth_num * 3, embed_dims * 4, kernel_size=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(embed_dims * 4, embed_dims, kernel_size=1),
        )

    def lift(
        self,
        feat_hw: tuple[int, int],
        lidar2img: Tensor,
        img_shape: tuple[int, int],
        img2lidar: Tensor | None = None,
    ) -> Tensor:
        """Frustum points of every feature pixel, in metres of the ego/LiDAR frame.

        Args:
            feat_hw: (H, W) of the feature map.
            lidar2img: (B, N, 4, 4) maps homogeneous ego points to (u*d, v*d, d, 1) image pixels.
            img_shape: (H_img, W_img) padded image size in pixels that the feature map covers.
            img2lidar: optional (B, N, 4, 4) inverse of ``lidar2img`` (computed when not given).

        Returns:
            (B, N, H, W, D, 3) points (float32, or float64 for float64 matrices).
        """
        h, w = feat_hw
        img_h, img_w = img_shape
        # Geometry in at least fp32 even under autocast (a bf16 4x4 camera inverse is unusable).
        dtype, device = torch.promote_types(lidar2img.dtype, torch.float32), lidar2img.device
        # Lifted positions of the feature cells in image pixels.
        v = (torch.arange(h, device=device, dtype=dtype) + self.pixel_offset) * (img_h / h)
        u = (torch.arange(w, device=device, dtype=dtype) + self.pixel_offset) * (img_w / w)
        i = torch.arange(self.depth_num, device=device, dtype=dtype)
        d = self.depth_start + self.depth_span * i * (i + 1) / (self.depth_num * (self.depth_num + 1))
        vv, uu, dd = torch.meshgrid(v, u, d, indexing='ij')  # [H, W, D]
        pix = torch.stack([uu * dd, vv * dd, dd, torch.ones_like(dd)], dim=-1)  # [H, W, D, 4]
        if img2lidar is None:
            img2lidar = torch.linalg.inv(lidar2img.to(dtype))  # [B, N, 4, 4]
        img2lidar = img2lidar.to(dtype)
        pts = torch.einsum('bnij,hwdj->bnhwdi', img2lidar, pix)
        return pts[..., :3]

    def forward(
        self,
        feat_hw: tuple[int, int],
        lidar2img: Tensor,
        img_shape: tuple[int, int],
        img2lidar: Tensor | None = None,
    ) -> Tensor:
        """Embeds the frustum of every feature pixel.

        Args:
            feat_hw: (H, W) of the feature map.
            lidar2img: (B, N, 4, 4) ego/LiDAR-to-image matrices of the augmented images.
            img_shape: (H_img, W_img) padded input image size.
            img2lidar: optional (B, N, 4, 4) inverse of ``lidar2img``.

        Returns:
            (B, N, C, H, W) position embedding.
        """
        if lidar2img.dim() != 4 or lidar2img.shape[-2:] != (4, 4):
            raise ValueError(f'lidar2img must be (B, N, 4, 4), got {tuple(lidar2img.shape)}')
        bsz, ncam = lidar2img.shape[:2]
        h, w = feat_hw
        pts = self.lift(feat_hw, lidar2img, img_shape, img2lidar)
        # From the configured floats (a float32 buffer cast up would not be the float64 range).
        range_min = pts.new_tensor(self.position_range[:3])
        range_size = pts.new_tensor(self.position_range[3:]) - range_min
        pts01 = (pts - range_min) / range_size
        if self.clamp_normalised:
            pts01 = pts01.clamp(self.eps, 1.0 - self.eps)
        coords = inverse_sigmoid(pts01, self.eps)  # [B, N, H, W, D, 3]
        coords = coords.reshape(bsz * ncam, h, w, self.depth_num * 3).permute(0, 3, 1, 2)
        weight_dtype = self.encoder[0].weight.dtype
        emb = self.encoder(coords.to(weight_dtype))
        return emb.view(bsz, ncam, self.embed_dims, h, w)
