"""Spatial cross-attention of 3D queries to multi-camera, multi-level image features through 2-D
deformable attention (the released encoder's fine-stream image attention)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from mmdet3d.registry import MODELS
from torch import Tensor, nn

from ...ops.msda import multi_scale_deformable_attn
from .post_norm_residual import PostNormResidual


def project_points(
    points: Tensor, ego2img: Tensor, img_hw: Sequence[int], min_depth: float = 1e-5
) -> tuple[Tensor, Tensor]:
    """Image reference points of metric 3D points.

    Args:
        points: (B, P, 3) ego metres.
        ego2img: (B, N, 4, 4) ego metres -> pixels ``(u d, v d, d, 1)``; the projection runs in its dtype.
        img_hw: (H, W) image pixels.
        min_depth: depths at or below are behind the camera.

    Returns:
        ref: (B, N, P, 2) ``(u / W, v / H) * 2 - 1`` (grid-sample space, [-1, 1] inside the image) in
        ``points``' dtype;
        valid: (B, N, P) bool, in front of the camera and strictly inside the image.
    """
    if ego2img.dim() != 4 or ego2img.shape[-2:] != (4, 4):
        raise ValueError(f'ego2img must be (B, N, 4, 4), got {tuple(ego2img.shape)}')
    pts = torch.cat((points, torch.ones_like(points[..., :1])), -1).to(ego2img.dtype)
    cam = torch.einsum('bnij,bpj->bnpi', ego2img, pts)
    depth = cam[..., 2]
    img_h, img_w = (float(v) for v in img_hw)
    uv = cam[..., :2] / depth.clamp(min=min_depth)[..., None]
    ref = uv / uv.new_tensor((img_w, img_h)) * 2 - 1
    valid = (depth > min_depth) & (ref.abs() < 1).all(-1)
    return ref.to(points.dtype), valid


def project_keypoints(
    coords01: Tensor,
    ego2img: Tensor,
    img_hw: Sequence[int],
    point_range: Sequence[float] | Tensor,
    min_depth: float = 1e-5,
) -> tuple[Tensor, Tensor]:
    """Image reference points of normalised 3D keypoints: :func:`project_points` of their metres.

    Args:
        coords01: (B, P, 3) keypoints (x, y, z) in [0, 1] of ``point_range``.
        ego2img, img_hw, min_depth: as :func:`project_points`.
        point_range: (x_min, y_min, z_min, x_max, y_max, z_max) metres (a tensor keeps its values,
            e.g. float32-rounded ones, and is used in the coordinates' dtype).

    Returns:
        ref (B, N, P, 2) in [-1, 1] and valid (B, N, P) bool, as :func:`project_points`.
    """
    box = torch.as_tensor(point_range).to(coords01)
    lo, hi = box[:3], box[3:]
    return project_points(coords01 * (hi - lo) + lo, ego2img, img_hw, min_depth)


@MODELS.register_module()
class LaGSMultiViewDeformableCrossAttention(PostNormResidual):
    """Per camera, every query samples ``num_points`` offsets around its reference point on each image
    level; the cameras that see the query are averaged, then ``output_proj`` and a post-norm residual.

    Offsets and weights come from ``query + query_pos``; offsets are (x, y) per head, level and
    point, in units of **half** a feature cell of their level (they are divided by (w_l, h_l) and added
    to the reference point in [-1, 1]); the weights are softmax-normalised over levels x points.
    The values are ``value_proj`` (a shared 1x1 conv) of each camera's map, split head-major into
    ``num_heads`` groups, sampled bilinearly with zero padding (``align_corners=False``, via mmcv's
    :func:`lags.ops.msda.multi_scale_deformable_attn`: mmcv's CUDA kernel where built, its PyTorch path
    otherwise). A query no camera sees gets ``output_proj(0)``.

    Args:
        embed_dims (int): C.
        num_heads (int): heads.
        num_levels (int): image levels (released: V99 1, R50 4).
        num_points (int): sampling points per head and level (released: 8).
        dropout (float): dropout of the residual branch (off in eval).
    """

    def __init__(
        self,
        embed_dims: int = 256,
        num_heads: int = 8,
        num_levels: int = 1,
        num_points: int = 8,
        dropout: float = 0.1,
        init_cfg=None,
    ) -> None:
        super().__init__(embed_dims, dropout, num_heads, init_cfg=init_cfg)
        self.num_levels = num_levels
        self.num_points = num_points
        self.sampling_offsets = nn.Linear(embed_dims, num_heads * num_levels * num_points * 2)
        self.attention_weights = nn.Linear(embed_dims, num_heads * num_levels * num_points)
        self.value_proj = nn.Conv2d(embed_dims, embed_dims, 1)
        self.output_proj = nn.Linear(embed_dims, embed_dims)

    def forward(
        self,
        query: Tensor,
        query_pos: Tensor | None,
        img_feats: Sequence[Tensor],
        ref_points: Tensor,
        ref_valid: Tensor,
    ) -> Tensor:
        """Attend.

        Args:
            query: (B, P, C).
            query_pos: (B, P, C) or None.
            img_feats: ``num_levels`` maps, each (B, N, C, h_l, w_l).
            ref_points: (B, N, P, 2) in [-1, 1] (:func:`project_keypoints`).
            ref_valid: (B, N, P) bool.

        Returns:
            (B, P, C).
        """
        if len(img_feats) != self.num_levels:
            raise ValueError(
                f'LaGSMultiViewDeformableCrossAttention: expected {self.num_levels} image levels, '
                f'got {len(img_feats)}'
            )
        bsz, num_query, dims = query.shape
        cams = img_feats[0].shape[1]
        if ref_points.shape != (bsz, cams, num_query, 2) or ref_valid.shape != (bsz, cams, num_query):
            raise ValueError(
                'LaGSMultiViewDeformableCrossAttention: ref_points / ref_valid must be '
                f'{(bsz, cams, num_query, 2)} / {(bsz, cams, num_query)}, got '
                f'{tuple(ref_points.shape)} / {tuple(ref_valid.shape)}'
            )
        heads, levels, points = self.num_heads, self.num_levels, self.num_points
        q = query if query_pos is None else query + query_pos
        offsets = self.sampling_offsets(q).view(bsz, num_query, heads, levels, points, 2)
        weights = self.attention_weights(q).view(bsz, num_query, heads, levels * points).softmax(-1)
        weights = weights.view(bsz, num_query, heads, levels, points)

        values, shapes = [], []
        for feat in img_feats:
            h, w = feat.shape[-2:]
            v = self.value_proj(feat.flatten(0, 1))  # (B N, C, h, w)
            values.append(v.flatten(2).transpose(1, 2))
            shapes.append((h, w))
        value = torch.cat(values, 1).view(bsz * cams, -1, heads, dims // heads)
        spatial_shapes = torch.as_tensor(shapes, dtype=torch.long, device=query.device)
        # mmcv samples at 2 * loc - 1 from [0, 1] locations; ours are ref + offset / (w, h) in [-1, 1].
        wh = spatial_shapes.flip(-1).to(query.dtype)  # (levels, 2) as (w, h)
        ref01 = (ref_points.flatten(0, 1) + 1) / 2  # (B N, P, 2)
        loc = ref01[:, :, None, None, None, :] + (offsets / (2 * wh)[:, None, :]).repeat_interleave(
            cams, dim=0
        )
        sampled = multi_scale_deformable_attn(
            value, spatial_shapes, loc, weights.repeat_interleave(cams, dim=0)
        )  # (B N, P, C)
        valid = ref_valid.to(query.dtype)
        sampled = (sampled.view(bsz, cams, num_query, dims) * valid[..., None]).sum(1)
        sampled = sampled / valid.sum(1).clamp(min=1)[..., None]
        return self.residual(query, self.output_proj(sampled))
