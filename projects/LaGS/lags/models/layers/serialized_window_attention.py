"""Sliding-window self-attention over a serialized point set (WSA; stages 7 and 9)."""

from collections.abc import Mapping

from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor, nn

from lags import ops

from ...structures import GridSpec
from .serialization_order import serialization_order


@MODELS.register_module()
class LaGSSerializedWindowAttention(BaseModule):
    """Multi-head WSA: serialize points, centred band attention, restore the input order.

    Points are sorted along a space-filling curve of their coordinates; query i attends to the
    serialized keys j with |i - j| <= window // 2 (``lags.ops.sliding_window_attention``, linear
    memory in the number of points). The positional embedding is added to queries and keys only.

    Args:
        grid (GridSpec | Mapping): the voxel grid; its range normalises coordinates for the curve.
        embed_dims (int): C.
        num_heads (int): attention heads; C must be divisible by it.
        window (int): w, the band width (paper: 1024).
        serialize_depth (int): curve depth, bits per axis (paper: 8).
        serialize_order (str): curve, see ``lags.ops.serialize`` (paper: 'hilbert').
        dropout (float): dropout on the output projection.
    """

    def __init__(
        self,
        grid: GridSpec | Mapping,
        embed_dims: int = 256,
        num_heads: int = 8,
        window: int = 1024,
        serialize_depth: int = 8,
        serialize_order: str = 'hilbert',
        dropout: float = 0.0,
        init_cfg: dict | None = None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        if embed_dims % num_heads:
            raise ValueError(f'embed_dims={embed_dims} is not divisible by num_heads={num_heads}')
        if window < 1:
            raise ValueError(f'window must be >= 1, got {window}')
        self.num_heads = num_heads
        self.window = window
        self.serialize_depth = serialize_depth
        self.serialize_order = serialize_order
        self.grid = GridSpec.coerce(grid)
        self.q_proj = nn.Linear(embed_dims, embed_dims)
        self.k_proj = nn.Linear(embed_dims, embed_dims)
        self.v_proj = nn.Linear(embed_dims, embed_dims)
        self.out_proj = nn.Linear(embed_dims, embed_dims)
        self.dropout = nn.Dropout(dropout)

    def _heads(self, x: Tensor) -> Tensor:
        b, length, c = x.shape
        return x.view(b, length, self.num_heads, c // self.num_heads).transpose(1, 2)

    def forward(self, x: Tensor, pos: Tensor, coords: Tensor) -> Tensor:
        """Attend within the serialized window.

        Args:
            x (Tensor): (B, P, C) point features in any order.
            pos (Tensor): (B, P, C) positional embedding, added to queries and keys.
            coords (Tensor): (B, P, 3) metres, define the serialization.

        Returns:
            Tensor: (B, P, C) attention output in the input order (no residual added).
        """
        if x.shape != pos.shape or coords.shape[:2] != x.shape[:2]:
            raise ValueError(
                f'x {tuple(x.shape)}, pos {tuple(pos.shape)} and coords {tuple(coords.shape)} disagree'
            )
        perm, inverse = serialization_order(
            coords, self.grid.range, self.serialize_depth, self.serialize_order
        )
        channels = x.shape[-1]
        idx = perm.unsqueeze(-1).expand(-1, -1, channels)
        xs = x.gather(1, idx)
        qk_in = xs + pos.gather(1, idx)
        out = ops.sliding_window_attention(
            self._heads(self.q_proj(qk_in)),
            self._heads(self.k_proj(qk_in)),
            self._heads(self.v_proj(xs)),
            self.window,
        )
        out = out.transpose(1, 2).reshape(xs.shape)
        out = self.dropout(self.out_proj(out))
        return out.gather(1, inverse.unsqueeze(-1).expand(-1, -1, channels))
