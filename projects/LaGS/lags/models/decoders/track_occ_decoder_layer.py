"""One layer of one query stream of the released dual-stream tracking head (decoder stage 14)."""

from __future__ import annotations

from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor, nn

from ..layers.post_norm_attention import LaGSPostNormAttention
from .deformable_attention_3d import LaGSDeformableAttention3D


@MODELS.register_module()
class TrackOccDecoderLayer(BaseModule):
    """Decoder layer of one query stream (instance/track queries or semantic queries), as released.

    Blocks in the released order, each with residual and post-LayerNorm: self-attention within the
    stream, cross-attention to the image tokens (keys carry the image position embedding), 3-D
    deformable cross-attention to the voxel volume V, cross-attention to the coarse Gaussians
    (optional), cross-attention to the other stream, FFN. The dense attentions are
    :class:`~lags.models.layers.LaGSPostNormAttention` (dropout on the attention weights and on the
    residual branch).

    Args:
        embed_dims: C.
        num_heads: heads of the dense attentions (released: 8).
        ffn_dims: hidden width of the FFN (released: 1024).
        deform_heads: heads of the 3-D deformable attention (released: 8).
        deform_points: sampling points per deformable head (released: 4).
        with_gaussian_attn: build the cross-attention to coarse Gaussians; False for an encoder
            without Gaussians (the COTR ablation of the paper's encoder table).
        dropout: dropout in attentions and FFN (released: 0.1).
        voxel_offset_unit: voxels per offset unit of the deformable attention (released: 0.5, its
            offsets are divided by the volume size in [-1, 1] grid space); its value projection has
            a bias (the released 1x1x1 ``value_proj`` conv).
    """

    #: Block order of the released layer (the keys of ``forward``'s trace).
    ORDER = ('self_attn', 'img_attn', 'voxel_attn', 'gauss_attn', 'stream_attn', 'ffn')

    def __init__(
        self,
        embed_dims: int = 256,
        num_heads: int = 8,
        ffn_dims: int = 1024,
        deform_heads: int = 8,
        deform_points: int = 4,
        with_gaussian_attn: bool = True,
        dropout: float = 0.1,
        voxel_offset_unit: float = 0.5,
        init_cfg: dict | None = None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        self.embed_dims = embed_dims
        self.with_gaussian_attn = with_gaussian_attn
        attn = dict(embed_dims=embed_dims, num_heads=num_heads, dropout=dropout, attn_drop=dropout)
        self.self_attn = LaGSPostNormAttention(**attn)
        self.stream_attn = LaGSPostNormAttention(**attn)
        self.img_attn = LaGSPostNormAttention(**attn)
        self.voxel_attn = LaGSDeformableAttention3D(
            embed_dims,
            deform_heads,
            deform_points,
            dropout=dropout,
            offset_unit=voxel_offset_unit,
            value_proj_bias=True,
        )
        self.voxel_norm = nn.LayerNorm(embed_dims)
        self.gauss_attn = LaGSPostNormAttention(**attn) if with_gaussian_attn else None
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
            reference_points: (B, Q, 3) normalised to [0, 1] over the volume, for the voxel attention.
            other: (B, Q_o, C) the other stream; other_pos (B, Q_o, C). Q_o = 0 skips that block.
            img_tokens: (B, L, C) image features of all cameras; img_pos (B, L, C).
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
            self_attn=lambda x: self.self_attn(x, query_pos),
            img_attn=lambda x: self.img_attn(x, query_pos, img_tokens, img_pos, img_key_padding_mask),
            voxel_attn=lambda x: self.voxel_norm(x + self.voxel_attn(x, reference_points, volume, query_pos)),
            gauss_attn=lambda x: (
                x if self.gauss_attn is None else self.gauss_attn(x, query_pos, gauss_feats, gauss_pos)
            ),
            stream_attn=lambda x: (
                self.stream_attn(x, query_pos, other, other_pos) if other.shape[1] > 0 else x
            ),
            ffn=lambda x: self.ffn_norm(x + self.ffn(x)),
        )
        x = query
        for name in self.ORDER:
            x = blocks[name](x)
            if trace is not None:
                trace[name] = x
        return x
