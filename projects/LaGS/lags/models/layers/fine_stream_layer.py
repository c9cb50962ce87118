"""Fine-stream encoder layer: WSA + spatial cross-attention + FFN (stage 7)."""

from collections.abc import Mapping, Sequence

from mmcv.cnn.bricks.transformer import FFN
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor, nn

from ...structures import GridSpec
from ..utils import inject_shared
from .serialized_window_attention import LaGSSerializedWindowAttention


@MODELS.register_module()
class LaGSFineStreamLayer(BaseModule):
    """One layer of the fine (many-point) stream.

    ``x = x + WSA(LN(x)); x = x + SCA(LN(x)); x = x + FFN(LN(x))`` (pre-norm residual blocks, as in
    Point Transformer V3). WSA runs over the Hilbert-serialized points with window ``window``; SCA is
    :class:`LaGSSpatialCrossAttention` (or the registered type ``sca_cfg`` names).

    Args:
        grid (GridSpec | Mapping): the voxel grid; its range normalises coordinates for the curve.
        embed_dims (int): C (paper: 256).
        num_heads (int): WSA heads.
        window (int): WSA window w (paper: 1024).
        ffn_channels (int): FFN hidden width (paper: 512).
        num_levels (int): image feature levels the SCA reads (paper, VoVNet: 1).
        sca_cfg (dict | None): config of the cross-attention (default type
            ``LaGSSpatialCrossAttention``, paper: 8 heads, 8 points). ``embed_dims`` and
            ``num_levels`` come from this layer (a different value in ``sca_cfg`` raises);
            ``dropout`` defaults to this layer's.
        serialize_depth (int): Hilbert depth (paper: 8).
        serialize_order (str): space-filling curve.
        dropout (float): dropout inside attention and FFN.
    """

    def __init__(
        self,
        grid: GridSpec | Mapping,
        embed_dims: int = 256,
        num_heads: int = 8,
        window: int = 1024,
        ffn_channels: int = 512,
        num_levels: int = 1,
        sca_cfg: dict | None = None,
        serialize_depth: int = 8,
        serialize_order: str = 'hilbert',
        dropout: float = 0.0,
        init_cfg: dict | None = None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        self.grid = GridSpec.coerce(grid)
        self.self_attn = LaGSSerializedWindowAttention(
            grid=self.grid,
            embed_dims=embed_dims,
            num_heads=num_heads,
            window=window,
            serialize_depth=serialize_depth,
            serialize_order=serialize_order,
            dropout=dropout,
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
        img_feats: Sequence[Tensor],
        lidar2img: Tensor,
        img_shape: Sequence[int],
    ) -> Tensor:
        """Refine the fine stream.

        Args:
            query (Tensor): (B, P, C) features.
            query_pos (Tensor): (B, P, C) positional embedding of ``coords``.
            coords (Tensor): (B, P, 3) metres.
            img_feats (Sequence[Tensor]): levels, each (B, N, C, H_l, W_l).
            lidar2img (Tensor): (B, N, 4, 4).
            img_shape (Sequence[int]): (H_img, W_img).

        Returns:
            Tensor: (B, P, C) refined features, same point order.
        """
        query = query + self.self_attn(self.norms[0](query), query_pos, coords)
        query = query + self.cross_attn(
            self.norms[1](query), query_pos, coords, img_feats, lidar2img, img_shape
        )
        return self.ffn(self.norms[2](query), identity=query)
