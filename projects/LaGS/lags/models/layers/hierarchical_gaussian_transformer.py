"""The released LaGS encoder transformer over a coarse and a fine Gaussian stream (or the fine one alone)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor, nn

from .hierarchical_gaussian_layer import LaGSHierarchicalGaussianLayer
from .multiview_deformable_cross_attention import project_keypoints
from .positional_encodings import (
    LaGSKeypointSineEncoding,
    LaGSMultiViewSineEncoding,
    LaGSPerspectiveRayEncoding,
    image_padding_mask,
)

#: Released voxel range (x_min, y_min, z_min, x_max, y_max, z_max), metres.
RELEASED_POINT_RANGE = (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4)


@MODELS.register_module()
class LaGSHierarchicalGaussianTransformer(BaseModule):
    """Refines the queries of a coarse and a fine Gaussian stream with ``num_layers``
    :class:`LaGSHierarchicalGaussianLayer` s against multi-camera image features.

    ``stream_names=('fine',)`` is the fine stream alone (the one-stream ablations): the same layers
    without their coarse ops and cross-stream attention, and without the image-token position
    embeddings (only the coarse stream attends to image tokens); the fine modules keep the
    two-stream transformer's names.

    Computed once before the layers (the coordinates do not move inside the transformer):
    ``img_projs[l]`` (1x1 conv to C) of every image level; each stream's query position embedding
    (:class:`LaGSKeypointSineEncoding` of its [0, 1] coordinates, one per stream); the image-token
    position embedding of level ``cross_attn_level``, :class:`LaGSPerspectiveRayEncoding` +
    :class:`LaGSMultiViewSineEncoding` (of the padding mask); the fine stream's reference points
    (:func:`project_keypoints`). The coarse stream attends to all cameras' tokens of level
    ``cross_attn_level`` (flattened as camera, row, column), the fine stream deformably to all levels.

    Args:
        embed_dims (int): C.
        num_layers (int): layers (released: 4).
        num_heads (int): heads of every attention.
        img_channels (Sequence[int]): channels of every image level given to :meth:`forward`
            (released: V99 ``(256,)``, R50 ``(256,) * 4``).
        cross_attn_level (int): the level the coarse stream attends to (released: V99 0, R50 2).
        point_range (Sequence[float]): the metric box of the [0, 1] query coordinates.
        stream_names (Sequence[str]): ``(coarse, fine)`` names, or ``(fine,)`` for the fine stream alone
            (its ``cross_attn_level``, ``ray_pos`` and ``image_pos`` are then unused).
        ffn_hidden (int): FFN width.
        fine_window (int): band of the fine self-attention.
        num_points (int): deformable sampling points.
        smsa (dict | None): :class:`SMSALayer` overrides (default ``coord_range`` =
            ``point_range``, as released).
        query_pos (dict | None): :class:`LaGSKeypointSineEncoding` overrides.
        ray_pos (dict | None): :class:`LaGSPerspectiveRayEncoding` overrides.
        image_pos (dict | None): :class:`LaGSMultiViewSineEncoding` overrides.
        dropout (float): residual-branch dropout (off in eval).
    """

    def __init__(
        self,
        embed_dims: int = 256,
        num_layers: int = 4,
        num_heads: int = 8,
        img_channels: Sequence[int] = (256,),
        cross_attn_level: int = 0,
        point_range: Sequence[float] = RELEASED_POINT_RANGE,
        stream_names: Sequence[str] = ('coarse', 'fine'),
        ffn_hidden: int = 512,
        fine_window: int = 1024,
        num_points: int = 8,
        smsa: dict | None = None,
        query_pos: dict | None = None,
        ray_pos: dict | None = None,
        image_pos: dict | None = None,
        dropout: float = 0.1,
        init_cfg=None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        img_channels = tuple(int(c) for c in img_channels)
        if not 0 <= cross_attn_level < len(img_channels):
            raise ValueError(
                f'LaGSHierarchicalGaussianTransformer: cross_attn_level {cross_attn_level} is not one of the '
                f'{len(img_channels)} image levels'
            )
        if len(point_range) != 6:
            raise ValueError(
                f'LaGSHierarchicalGaussianTransformer: point_range needs 6 values, got {point_range}'
            )
        self.embed_dims = embed_dims
        self.cross_attn_level = cross_attn_level
        self.point_range = tuple(float(v) for v in point_range)
        self.stream_names = tuple(str(s) for s in stream_names)
        if len(self.stream_names) not in (1, 2):
            raise ValueError(
                'LaGSHierarchicalGaussianTransformer: needs (coarse, fine) or (fine,) stream names, '
                f'got {self.stream_names}'
            )
        self.two_streams = len(self.stream_names) == 2
        # The released model keeps the box in a float32 buffer, so its metric keypoints use the
        # float32-rounded bounds (5.4 -> 5.400000095...) also in float64; so do ours.
        self.register_buffer(
            'point_range_f32', torch.tensor(self.point_range, dtype=torch.float32), persistent=False
        )
        self.img_projs = nn.ModuleList(nn.Conv2d(c, embed_dims, 1) for c in img_channels)
        self.query_pos_embeds = nn.ModuleDict(
            {
                s: LaGSKeypointSineEncoding(embed_dims=embed_dims, **(query_pos or {}))
                for s in self.stream_names
            }
        )
        # The image-token position embeddings serve the coarse stream's attention to all tokens.
        self.ray_pos_embed = self.image_pos_embed = None
        if self.two_streams:
            self.ray_pos_embed = LaGSPerspectiveRayEncoding(
                **{'embed_dims': embed_dims, 'position_range': self.point_range, **(ray_pos or {})}
            )
            self.image_pos_embed = LaGSMultiViewSineEncoding(embed_dims=embed_dims, **(image_pos or {}))
        smsa = {'coord_range': self.point_range, **(smsa or {})} if self.two_streams else None
        self.layers = nn.ModuleList(
            LaGSHierarchicalGaussianLayer(
                embed_dims=embed_dims,
                num_heads=num_heads,
                ffn_hidden=ffn_hidden,
                fine_window=fine_window,
                num_img_levels=len(img_channels),
                num_points=num_points,
                stream_names=self.stream_names,
                smsa=smsa,
                dropout=dropout,
            )
            for _ in range(num_layers)
        )

    def prepare(
        self,
        img_feats: Sequence[Tensor],
        coords01: Mapping[str, Tensor],
        ego2img: Tensor,
        img2ego: Tensor,
        img_hw: Sequence[int],
        img_padding: Sequence[int] = (0, 0, 0, 0),
    ) -> dict:
        """The inputs every layer shares (see :meth:`forward` for the arguments).

        Returns:
            dict: ``img_feats`` (projected levels, each (B, N, C, h, w)); with two streams
            ``img_pos_ray`` and ``img_pos_sine`` (B, N, C, h, w) of the cross-attention level,
            ``img_tokens`` / ``img_tokens_pos`` (B, N h w, C) and ``img_tokens_mask`` (B, N h w) bool
            (True = padding); and per stream ``query_pos`` (B, P, C), ``coords`` (B, P, 3), ``ref_points``
            (B, N, P, 2), ``ref_valid`` (B, N, P).
        """
        if len(img_feats) != len(self.img_projs):
            raise ValueError(
                f'LaGSHierarchicalGaussianTransformer: expected {len(self.img_projs)} image levels, '
                f'got {len(img_feats)}'
            )
        missing = set(self.stream_names) - set(coords01)
        if missing:
            raise ValueError(f'LaGSHierarchicalGaussianTransformer: coords01 lacks streams {sorted(missing)}')
        projected = []
        for proj, feat in zip(self.img_projs, img_feats):
            if feat.dim() != 5:
                raise ValueError(
                    f'LaGSHierarchicalGaussianTransformer: image features must be (B, N, C, h, w), '
                    f'got {tuple(feat.shape)}'
                )
            out = proj(feat.flatten(0, 1))
            projected.append(out.view(*feat.shape[:2], *out.shape[1:]))
        ctx = dict(img_feats=projected, query_pos={}, coords={}, ref_points={}, ref_valid={})
        if self.two_streams:
            tokens = projected[self.cross_attn_level]
            bsz, cams, _, h, w = tokens.shape
            mask = image_padding_mask((h, w), img_hw, img_padding, tokens.device).expand(bsz, cams, h, w)
            pos_sine = self.image_pos_embed(mask, tokens.dtype)
            pos_ray = self.ray_pos_embed(img2ego.to(tokens.dtype), (h, w), img_hw)
            ctx.update(
                img_pos_sine=pos_sine,
                img_pos_ray=pos_ray,
                img_tokens=tokens.permute(0, 1, 3, 4, 2).reshape(bsz, cams * h * w, -1),
                img_tokens_pos=(pos_ray + pos_sine).permute(0, 1, 3, 4, 2).reshape(bsz, cams * h * w, -1),
                img_tokens_mask=mask.reshape(bsz, cams * h * w),
            )
        for name in self.stream_names:
            c = coords01[name]
            ctx['coords'][name] = c
            ctx['query_pos'][name] = self.query_pos_embeds[name](c)
            ref, valid = project_keypoints(c, ego2img, img_hw, self.point_range_f32)
            ctx['ref_points'][name], ctx['ref_valid'][name] = ref, valid
        return ctx

    def forward(
        self,
        img_feats: Sequence[Tensor],
        queries: Mapping[str, Tensor],
        coords01: Mapping[str, Tensor],
        ego2img: Tensor,
        img2ego: Tensor,
        img_hw: Sequence[int],
        img_padding: Sequence[int] = (0, 0, 0, 0),
    ) -> dict[str, Tensor]:
        """Refine.

        Args:
            img_feats: image levels, each (B, N, C_l, h_l, w_l).
            queries: stream name -> (B, P_s, C) features (the fine stream in serialized order).
            coords01: stream name -> (B, P_s, 3) centres (x, y, z) normalised to [0, 1] of
                ``point_range``.
            ego2img: (B, N, 4, 4) ego metres -> pixels ``(u d, v d, d, 1)``.
            img2ego: (B, N, 4, 4) its inverse (used by the coarse stream's image-token embedding).
            img_hw: (H, W) image pixels (after augmentation and padding).
            img_padding: (left, right, top, bottom) padding pixels of the images.

        Returns:
            dict[str, Tensor]: stream name -> (B, num_layers, P_s, C), every layer's output.
        """
        ctx = self.prepare(img_feats, coords01, ego2img, img2ego, img_hw, img_padding)
        missing = set(self.stream_names) - set(queries)
        if missing:
            raise ValueError(f'LaGSHierarchicalGaussianTransformer: queries lacks streams {sorted(missing)}')
        fine_name = self.stream_names[-1]
        coarse_name = self.stream_names[0] if self.two_streams else None
        coarse, fine = (queries[coarse_name] if self.two_streams else None), queries[fine_name]
        outs: dict[str, list[Tensor]] = {name: [] for name in self.stream_names}
        for layer in self.layers:
            coarse, fine = layer(coarse, fine, ctx)
            outs[fine_name].append(fine)
            if self.two_streams:
                outs[coarse_name].append(coarse)
        return {name: torch.stack(v, 1) for name, v in outs.items()}
