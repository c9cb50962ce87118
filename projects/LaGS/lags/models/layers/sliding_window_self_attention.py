"""Sliding-window self-attention over an ordered token sequence with a post-norm residual (the
released encoder's fine-stream self-attention)."""

from __future__ import annotations

from mmdet3d.registry import MODELS
from torch import Tensor, nn

from ...ops.window_attention import sliding_window_attention
from .post_norm_residual import PostNormResidual


@MODELS.register_module()
class LaGSSlidingWindowSelfAttention(PostNormResidual):
    """Token i attends to the tokens j with ``|i - j| <= window // 2`` of the given order.

    ``q, k = proj(x + pos)``, ``v = proj(x)``, scaled dot product per head, ``out_proj``, then
    ``norm(x + dropout(.))``. The order of the sequence is the caller's (the released model feeds
    the sampled fine queries in their serialized order).

    Args:
        embed_dims (int): C.
        num_heads (int): attention heads.
        window (int): band width (released: 1024).
        dropout (float): dropout of the residual branch (off in eval).
    """

    def __init__(
        self,
        embed_dims: int = 256,
        num_heads: int = 8,
        window: int = 1024,
        dropout: float = 0.1,
        init_cfg=None,
    ) -> None:
        super().__init__(embed_dims, dropout, num_heads, init_cfg=init_cfg)
        self.window = window
        self.q_proj = nn.Linear(embed_dims, embed_dims)
        self.k_proj = nn.Linear(embed_dims, embed_dims)
        self.v_proj = nn.Linear(embed_dims, embed_dims)
        self.out_proj = nn.Linear(embed_dims, embed_dims)

    def forward(self, query: Tensor, query_pos: Tensor | None = None) -> Tensor:
        """query (B, L, C), query_pos (B, L, C) | None -> (B, L, C)."""
        with_pos = query if query_pos is None else query + query_pos
        out = sliding_window_attention(
            self.split_heads(self.q_proj(with_pos)),
            self.split_heads(self.k_proj(with_pos)),
            self.split_heads(self.v_proj(query)),
            self.window,
        )
        out = out.transpose(1, 2).reshape(query.shape)
        return self.residual(query, self.out_proj(out))
