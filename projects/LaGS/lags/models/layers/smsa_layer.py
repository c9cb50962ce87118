"""Serialized Multi-Stream Attention (SMSA, stage 9): the only place where streams exchange information."""

from collections.abc import Mapping, Sequence

import torch
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor, nn

from ...structures import GridSpec
from .serialized_window_attention import LaGSSerializedWindowAttention


@MODELS.register_module()
class SMSALayer(BaseModule):
    """Merge all streams, re-serialize the union, window-attend, restore and split.

    Each stream's positional embedding gets a learned level embedding (added to queries and keys
    only), the point sets are concatenated, serialized together along the curve so that points of
    different streams that are close in space are interleaved, processed by WSA, and restored to
    the input order with the inverse permutation (``LaGSSerializedWindowAttention`` does both) before
    being split back into streams. A pre-norm residual block: ``x = x + WSA(LN(x))``.

    Args:
        grid (GridSpec | Mapping): the voxel grid; its range normalises coordinates for the curve.
        num_streams (int): number of streams merged.
        embed_dims (int): C.
        num_heads (int): WSA heads.
        window (int): WSA window (paper: 1024).
        serialize_depth (int): Hilbert depth (paper: 8).
        serialize_order (str): space-filling curve.
        dropout (float): attention dropout.
    """

    def __init__(
        self,
        grid: GridSpec | Mapping,
        num_streams: int = 2,
        embed_dims: int = 256,
        num_heads: int = 8,
        window: int = 1024,
        serialize_depth: int = 8,
        serialize_order: str = 'hilbert',
        dropout: float = 0.0,
        init_cfg: dict | None = None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        if num_streams < 1:
            raise ValueError(f'num_streams must be >= 1, got {num_streams}')
        self.grid = GridSpec.coerce(grid)
        self.num_streams = num_streams
        self.level_embed = nn.Parameter(torch.zeros(num_streams, embed_dims))
        nn.init.normal_(self.level_embed, std=0.02)
        self.norm = nn.LayerNorm(embed_dims)
        self.attn = LaGSSerializedWindowAttention(
            grid=self.grid,
            embed_dims=embed_dims,
            num_heads=num_heads,
            window=window,
            serialize_depth=serialize_depth,
            serialize_order=serialize_order,
            dropout=dropout,
        )

    def forward(
        self, queries: Sequence[Tensor], query_pos: Sequence[Tensor], coords: Sequence[Tensor]
    ) -> list[Tensor]:
        """Exchange information between streams.

        Args:
            queries (Sequence[Tensor]): per stream s, (B, P_s, C).
            query_pos (Sequence[Tensor]): per stream, (B, P_s, C).
            coords (Sequence[Tensor]): per stream, (B, P_s, 3) metres.

        Returns:
            list[Tensor]: per stream, (B, P_s, C) updated features in the input order.
        """
        if not len(queries) == len(query_pos) == len(coords) == self.num_streams:
            raise ValueError(
                f'SMSALayer built for {self.num_streams} streams got {len(queries)} queries, '
                f'{len(query_pos)} embeddings and {len(coords)} coordinate sets'
            )
        sizes = [q.shape[1] for q in queries]
        x = torch.cat(list(queries), 1)
        pos = torch.cat([p + self.level_embed[s] for s, p in enumerate(query_pos)], 1)
        x = x + self.attn(self.norm(x), pos, torch.cat(list(coords), 1))
        return list(x.split(sizes, dim=1))
