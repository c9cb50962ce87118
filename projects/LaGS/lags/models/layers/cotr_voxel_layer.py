"""Dense voxel encoder layer of the COTR baseline: 3D deformable self-attention + SCA + FFN."""

from collections.abc import Sequence

from mmcv.cnn.bricks.transformer import FFN
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor, nn

from ..decoders.deformable_attention_3d import LaGSDeformableAttention3D
from ..utils import inject_shared


@MODELS.register_module()
class LaGSCOTRVoxelLayer(BaseModule):
    """One layer over every voxel of a compact grid (the dense baseline of the paper's ablation).

    ``x = x + DA3D(LN(x)); x = x + SCA(LN(x)); x = x + FFN(LN(x))``: voxels attend to deformable
    3D neighbourhoods of the same volume (the decoder's :class:`LaGSDeformableAttention3D`, used
    here as self-attention) and to the cameras, the operations the latent Gaussian encoder replaces.

    Args:
        embed_dims (int): C.
        num_heads (int): heads of the 3D deformable self-attention.
        num_points (int): 3D sampling points per head.
        ffn_channels (int): FFN hidden width.
        num_levels (int): image feature levels the SCA reads.
        sca_cfg (dict | None): config of the cross-attention (default type
            ``LaGSSpatialCrossAttention``). ``embed_dims`` and ``num_levels`` come from this layer
            (a different value in ``sca_cfg`` raises); ``dropout`` defaults to this layer's.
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
        self.cross_attn = MODELS.build(
            inject_shared(
                {'dropout': dropout, **(sca_cfg or {})},
                'LaGSSpatialCrossAttention',
                embed_dims=embed_dims,
                num_levels=num_levels,
            )
        )
        self.ffn = FFN(embed_dims=embed_dims, feedforward_channels=ffn_channels, ffn_drop=dropout)
        self.norms = nn.ModuleList(nn.LayerNorm(embed_dims) for _ in range(3))

    def forward(
        self,
        query: Tensor,
        query_pos: Tensor,
        coords: Tensor,
        ref01: Tensor,
        grid_shape: Sequence[int],
        img_feats: Sequence[Tensor],
        lidar2img: Tensor,
        img_shape: Sequence[int],
    ) -> Tensor:
        """Refine all voxels.

        Args:
            query (Tensor): (B, X * Y * Z, C) voxel features, flattened x-major like ``volume.flatten(2)``.
            query_pos (Tensor): (B, X * Y * Z, C).
            coords (Tensor): (B, X * Y * Z, 3) voxel centres in metres.
            ref01 (Tensor): (B, X * Y * Z, 3) the same centres normalised to [0, 1].
            grid_shape (Sequence[int]): (X, Y, Z) of the compact grid.
            img_feats (Sequence[Tensor]): levels, each (B, N, C, H_l, W_l).
            lidar2img (Tensor): (B, N, 4, 4).
            img_shape (Sequence[int]): (H_img, W_img).

        Returns:
            Tensor: (B, X * Y * Z, C).
        """
        x = self.norms[0](query)
        volume = x.transpose(1, 2).reshape(x.shape[0], x.shape[2], *grid_shape)
        query = query + self.self_attn(x, ref01, volume, query_pos=query_pos)
        query = query + self.cross_attn(
            self.norms[1](query), query_pos, coords, img_feats, lidar2img, img_shape
        )
        return self.ffn(self.norms[2](query), identity=query)
