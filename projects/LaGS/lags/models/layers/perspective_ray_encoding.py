"""PETR-style position embedding of camera rays: points at a set of depths along every feature cell's
ray, normalised to a metric range, through an MLP."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from mmdet.models.layers import inverse_sigmoid
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor, nn

#: Spacing of the depth bins :class:`LaGSPerspectiveRayEncoding` understands.
DEPTH_SCALINGS = ('linear', 'quadratic')


@MODELS.register_module()
class LaGSPerspectiveRayEncoding(BaseModule):
    """(B, N, 4, 4) image -> ego transforms -> (B, N, C, h, w) ray position embedding.

    Cell (i, j) of an h x w feature map looks along pixel ``(u, v) = (j * W / w, i * H / h)`` of the
    H x W image (the cell's corner, no half-pixel shift). ``depth_bins`` depths ``d_k`` (linear:
    ``d0 + k (d1 - d0) / D``; quadratic: ``d0 + k (k + 1) (d1 - d0) / (D (D + 1))``) give the points
    ``img2ego @ [u d, v d, d, 1]``, normalised to [0, 1] by ``position_range``; the channels are ordered
    depth-major (``3 k + axis``), mapped by ``inverse_sigmoid`` and an MLP of 1x1 convs
    (released: 64 quadratic bins in [1, 45] m, 192 -> 1024 -> 256).

    Args:
        embed_dims (int): C.
        depth_bins (int): D.
        depth_range (Sequence[float]): (d0, d1) metres.
        position_range (Sequence[float]): (x_min, y_min, z_min, x_max, y_max, z_max) metres.
        scaling (str): 'linear' or 'quadratic' depth spacing.
        hidden_dims (int): width of the MLP.
        depth_eps (float): lower clamp of the depth multiplying (u, v).
        sigmoid_eps (float): ``inverse_sigmoid`` clamp.
    """

    def __init__(
        self,
        embed_dims: int = 256,
        depth_bins: int = 64,
        depth_range: Sequence[float] = (1.0, 45.0),
        position_range: Sequence[float] = (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4),
        scaling: str = 'quadratic',
        hidden_dims: int = 1024,
        depth_eps: float = 1e-5,
        sigmoid_eps: float = 1e-5,
        init_cfg=None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        if scaling not in DEPTH_SCALINGS:
            raise ValueError(
                f'LaGSPerspectiveRayEncoding: scaling must be one of {DEPTH_SCALINGS}, got {scaling!r}'
            )
        if len(position_range) != 6 or len(depth_range) != 2:
            raise ValueError(
                'LaGSPerspectiveRayEncoding: position_range needs 6 values and depth_range 2, got '
                f'{tuple(position_range)} and {tuple(depth_range)}'
            )
        self.embed_dims = embed_dims
        self.depth_bins = depth_bins
        self.depth_range = tuple(float(v) for v in depth_range)
        self.position_range = tuple(float(v) for v in position_range)
        self.scaling = scaling
        self.depth_eps = depth_eps
        self.sigmoid_eps = sigmoid_eps
        self.mlp = nn.Sequential(
            nn.Conv2d(3 * depth_bins, hidden_dims, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(hidden_dims, embed_dims, 1),
        )

    def depths(self, dtype: torch.dtype = torch.float32, device=None) -> Tensor:
        """(D,) bin depths, metres."""
        k = torch.arange(self.depth_bins, dtype=dtype, device=device)
        near, far = self.depth_range
        if self.scaling == 'linear':
            return near + k * (far - near) / self.depth_bins
        return near + k * (k + 1) * (far - near) / (self.depth_bins * (self.depth_bins + 1))

    def ray_points(self, img2ego: Tensor, feat_hw: Sequence[int], img_hw: Sequence[int]) -> Tensor:
        """(B, N, 4, 4) -> (B, N, h, w, D, 3) ego points along every cell's ray, normalised to [0, 1]."""
        if img2ego.dim() != 4 or img2ego.shape[-2:] != (4, 4):
            raise ValueError(
                f'LaGSPerspectiveRayEncoding: img2ego must be (B, N, 4, 4), got {tuple(img2ego.shape)}'
            )
        h, w = (int(v) for v in feat_hw)
        img_h, img_w = (float(v) for v in img_hw)
        dtype, device = img2ego.dtype, img2ego.device
        v = torch.arange(h, dtype=dtype, device=device) * img_h / h
        u = torch.arange(w, dtype=dtype, device=device) * img_w / w
        d = self.depths(dtype, device)
        vv, uu, dd = torch.meshgrid(v, u, d, indexing='ij')  # (h, w, D)
        dm = dd.clamp(min=self.depth_eps)
        pix = torch.stack((uu * dm, vv * dm, dd, torch.ones_like(dd)), dim=-1)  # (h, w, D, 4)
        pts = torch.einsum('bnij,hwdj->bnhwdi', img2ego, pix)[..., :3]
        lo = pts.new_tensor(self.position_range[:3])
        hi = pts.new_tensor(self.position_range[3:])
        return (pts - lo) / (hi - lo)

    def forward(self, img2ego: Tensor, feat_hw: Sequence[int], img_hw: Sequence[int]) -> Tensor:
        """img2ego (B, N, 4, 4) (pixels ``[u d, v d, d, 1]`` -> ego metres), feature (h, w), image
        (H, W) pixels -> (B, N, C, h, w)."""
        pts = self.ray_points(img2ego, feat_hw, img_hw)
        bsz, cams, h, w = pts.shape[:4]
        feats = pts.permute(0, 1, 4, 5, 2, 3).reshape(bsz * cams, self.depth_bins * 3, h, w)
        out = self.mlp(inverse_sigmoid(feats, self.sigmoid_eps))
        return out.view(bsz, cams, self.embed_dims, h, w)
