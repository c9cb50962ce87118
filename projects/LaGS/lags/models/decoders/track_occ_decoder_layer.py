"""One layer of the panoptic mask decoder for one query stream (decoder stage 14)."""

from __future__ import annotations

from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor, nn

from .deformable_attention_3d import LaGSDeformableAttention3D


class _ResidualAttention(nn.Module):
    """Multi-head attention + dropout + residual + post-LayerNorm (DETR/PETR style)."""

    def __init__(self, embed_dims: int, num_heads: int, dropout: float) -> None:
        super().__init__()
        self.attn = nn.MultiheadAttention(embed_dims, num_heads, dropout=dropout, batch_first=True)
        self.dropout = nn.Dropout(dropout)
        self.norm = nn.LayerNorm(embed_dims)

    def forward(
        self,
        query: Tensor,
        query_pos: Tensor,
        key: Tensor,
        key_pos: Tensor | None,
        value: Tensor,
        key_padding_mask: Tensor | None = None,
    ) -> Tensor:
        k = key if key_pos is None else key + key_pos
        out = self.attn(query + query_pos, k, value, key_padding_mask=key_padding_mask, need_weights=False)[0]
        return self.norm(query + self.dropout(out))


@MODELS.register_module()
class TrackOccDecoderLayer(BaseModule):
    """Decoder layer of one query stream (detection/track queries or semantic queries).

    Blocks in order, each with residual and post-LayerNorm: self-attention within the stream,
    cross-attention to the other stream, cross-attention to the image tokens (keys carry the PETR 3D
    position embedding), 3D deformable cross-attention to the voxel volume V, cross-attention to the
    coarse Gaussians (optional), FFN.

    Args:
        embed_dims: C.
        num_heads: heads of the dense attentions.
        ffn_dims: hidden width of the FFN (paper: 1024).
        deform_heads: heads of the 3D deformable attention (paper: 8).
        deform_points: sampling points per deformable head (paper: 4).
        with_gaussian_attn: build the cross-attention to coarse Gaussians (hierarchical encoder).
        dropout: dropout in attentions and FFN.
        op_order: ``'stream_first'`` (self-attention, other stream, image, voxels, Gaussians, FFN) or
            ``'released'``, the released LaGS order (self-attention, image, voxels, Gaussians, other
            stream, FFN).
        voxel_attn_cfg: extra arguments of the ``LaGSDeformableAttention3D`` (the released model:
            ``dict(offset_unit=0.5, value_proj_bias=True)``).
    """

    OP_ORDERS = ('stream_first', 'released')

    def __init__(
        self,
        embed_dims: int = 256,
        num_heads: int = 8,
        ffn_dims: int = 1024,
        deform_heads: int = 8,
        deform_points: int = 4,
        with_gaussian_attn: bool = True,
        dropout: float = 0.1,
        op_order: str = 'stream_first',
        voxel_attn_cfg: dict | None = None,
        init_cfg: dict | None = None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        if op_order not in self.OP_ORDERS:
            raise ValueError(f'op_order must be one of {self.OP_ORDERS}, got {op_order!r}')
        self.op_order = op_order
        self.embed_dims = embed_dims
        self.with_gaussian_attn = with_gaussian_attn
        self.self_attn = _ResidualAttention(embed_dims, num_heads, dropout)
        self.stream_attn = _ResidualAttention(embed_dims, num_heads, dropout)
        self.img_attn = _ResidualAttention(embed_dims, num_heads, dropout)
        self.voxel_attn = LaGSDeformableAttention3D(
            embed_dims, deform_heads, deform_points, dropout=dropout, **dict(voxel_attn_cfg or {})
        )
        self.voxel_norm = nn.LayerNorm(embed_dims)
        self.gauss_attn = _ResidualAttention(embed_dims, num_heads, dropout) if with_gaussian_attn else None
        self.ffn = nn.Sequential(
            nn.Linear(embed_dims, ffn_dims),
            nn.ReLU(inplace=True),
            nn.Dropout(dropout),
            nn.Linear(ffn_dims, embed_dims),
            nn.Dropout(dropout),
        )
        self.ffn_norm = nn.LayerNorm(embed_dims)

    def forward(
        self,
        query: Tensor,
        query_pos: Tensor,
        reference_points: Tensor,
        other: Tensor,
        other_pos: Tensor,
        img_tokens: Tensor,
        img_pos: Tensor,
        volume: Tensor,
        gauss_feats: Tensor | None = None,
        gauss_pos: Tensor | None = None,
        img_key_padding_mask: Tensor | None = None,
        trace: dict | None = None,
    ) -> Tensor:
        """Updates one stream.

        Args:
            query: (B, Q, C) queries of this stream; query_pos (B, Q, C) their positional embedding.
            reference_points: (B, Q, 3) normalised to [0, 1] over the grid, for the voxel attention.
            other: (B, Q_o, C) the other stream (as it entered this layer); other_pos (B, Q_o, C).
            img_tokens: (B, L, C) image features of all cameras and levels; img_pos (B, L, C).
            volume: (B, C, X, Y, Z) voxel features V.
            gauss_feats: (B, G, C) coarse Gaussian features; gauss_pos (B, G, C). Ignored when the
                layer was built without Gaussian attention; required when it was.
            img_key_padding_mask: optional (B, L) bool, True for padded image tokens (ignored keys).
            trace: optional dict that receives the output of every block under its name.

        Returns:
            (B, Q, C) updated queries.
        """
        if self.gauss_attn is not None and (gauss_feats is None or gauss_pos is None):
            raise ValueError(
                'TrackOccDecoderLayer was built with with_gaussian_attn=True but got no gauss_feats/'
                'gauss_pos; pass the coarse Gaussians or set with_gaussian_attn=False'
            )
        blocks = dict(
            self_attn=lambda x: self.self_attn(x, query_pos, x, query_pos, x),
            stream_attn=lambda x: (
                self.stream_attn(x, query_pos, other, other_pos, other) if other.shape[1] > 0 else x
            ),
            img_attn=lambda x: self.img_attn(
                x, query_pos, img_tokens, img_pos, img_tokens, img_key_padding_mask
            ),
            voxel_attn=lambda x: self.voxel_norm(x + self.voxel_attn(x, reference_points, volume, query_pos)),
            gauss_attn=lambda x: (
                x
                if self.gauss_attn is None
                else self.gauss_attn(x, query_pos, gauss_feats, gauss_pos, gauss_feats)
            ),
            ffn=lambda x: self.ffn_norm(x + self.ffn(x)),
        )
        if self.op_order == 'released':
            order = ('self_attn', 'img_attn', 'voxel_attn', 'gauss_attn', 'stream_attn', 'ffn')
        else:
            order = ('self_attn', 'stream_attn', 'img_attn', 'voxel_attn', 'gauss_attn', 'ffn')
        x = query
        for name in order:
            x = blocks[name](x)
            if trace is not None:
                trace[name] = x
        return x
