"""Dense voxel encoder layer of the COTR baseline: 3D deformable self-attention, spatial
cross-attention and FFN, each with a post-norm residual."""

from collections.abc import Sequence

from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor, nn

from ..decoders.deformable_attention_3d import LaGSDeformableAttention3D
from ..utils import inject_shared
from .post_norm_ffn import LaGSPostNormFFN


@MODELS.register_module()
class LaGSCOTRVoxelLayer(BaseModule):
    """One layer over every voxel of a compact grid (the dense baseline of the paper's ablation).

    COTR's post-norm operation order (self-attention, norm, cross-attention, norm, FFN, norm):
    ``x = LN(x + DA3D(x)); x = SCA(x); x = FFN(x)``. Voxels attend to deformable 3D neighbourhoods
    of the same volume (the decoder's :class:`LaGSDeformableAttention3D`, used here as
    self-attention) and to the cameras through the latent Gaussian encoder's own fine image
    attention (:class:`LaGSMultiViewDeformableCrossAttention`, BEVFormer-style: averaged over the
    cameras that see the voxel, post-norm residual inside) and its FFN (:class:`LaGSPostNormFFN`),
    so that the ablation differs from LaGS in the queries, not in the operators.

    Args:
        embed_dims (int): C.
        num_heads (int): heads of the 3D deformable self-attention.
        num_points (int): 3D sampling points per head.
        ffn_channels (int): FFN hidden width.
        num_levels (int): image feature levels the SCA reads.
        sca_cfg (dict | None): config of the cross-attention (default type
            ``LaGSMultiViewDeformableCrossAttention``: 8 heads, 8 points). ``embed_dims`` and
            ``num_levels`` come from this layer (a different value in ``sca_cfg`` raises); ``dropout``
            defaults to this layer's.
        dropout (float): attention / FFN dropout.
    """

    def __init__(
        self,
        embed_dims: int = 256,
        num_heads: int = 8,
        num_points: int = 4,
        ffn_channels: int = 512,
        num_levels: int = 1,
        sca_cfg: dict | None = None,
        dropout: float = 0.0,
        init_cfg: dict | None = None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        self.self_attn = LaGSDeformableAttention3D(
            embed_dims=embed_dims, num_heads=num_heads, num_points=num_points, dropout=dropout
        )
        self.self_attn_norm = nn.LayerNorm(embed_dims)
        self.cross_attn = MODELS.build(
            inject_shared(
                {'dropout': dropout, **(sca_cfg or {})},
                'LaGSMultiViewDeformableCrossAttention',
                embed_dims=embed_dims,
                num_levels=num_levels,
            )
        )
        self.ffn = LaGSPostNormFFN(embed_dims=embed_dims, hidden_dims=ffn_channels, dropout=dropout)

    def forward(
        self,
        query: Tensor,
        query_pos: Tensor,
        ref01: Tensor,
        grid_shape: Sequence[int],
        img_feats: Sequence[Tensor],
        ref_points: Tensor,
        ref_valid: Tensor,
    ) -> Tensor:
        """Refine all voxels.

        Args:
            query (Tensor): (B, X * Y * Z, C) voxel features, flattened x-major like ``volume.flatten(2)``.
            query_pos (Tensor): (B, X * Y * Z, C).
            ref01 (Tensor): (B, X * Y * Z, 3) the voxel centres normalised to [0, 1] of the grid.
            grid_shape (Sequence[int]): (X, Y, Z) of the compact grid.
            img_feats (Sequence[Tensor]): levels, each (B, N, C, H_l, W_l).
            ref_points (Tensor): (B, N, X * Y * Z, 2) the centres in every image, in [-1, 1]
                (:func:`lags.models.layers.project_points`).
            ref_valid (Tensor): (B, N, X * Y * Z) bool, the centre is seen by the camera.

        Returns:
            Tensor: (B, X * Y * Z, C).
        """
        volume = query.transpose(1, 2).reshape(query.shape[0], query.shape[2], *grid_shape)
        query = self.self_attn_norm(query + self.self_attn(query, ref01, volume, query_pos=query_pos))
        query = self.cross_attn(query, query_pos, img_feats, ref_points, ref_valid)
        return self.ffn(query)
