"""Multi-head attention with a post-norm residual (the released encoder's self/cross-attention op)."""

from __future__ import annotations

from mmdet3d.registry import MODELS
from torch import Tensor, nn

from .post_norm_residual import PostNormResidual


@MODELS.register_module()
class LaGSPostNormAttention(PostNormResidual):
    """``norm(query + dropout(MHA(query + query_pos, key + key_pos, key)))``.

    Self-attention when ``key`` is None (keys and values are the queries). The attention is
    :class:`torch.nn.MultiheadAttention` (``batch_first``; packed q/k/v input projection).

    Args:
        embed_dims (int): C.
        num_heads (int): attention heads.
        dropout (float): dropout of the residual branch (off in eval).
        attn_drop (float): dropout of the attention weights.
    """

    def __init__(
        self,
        embed_dims: int = 256,
        num_heads: int = 8,
        dropout: float = 0.1,
        attn_drop: float = 0.0,
        init_cfg=None,
    ) -> None:
        super().__init__(embed_dims, dropout, num_heads, init_cfg=init_cfg)
        self.attn = nn.MultiheadAttention(embed_dims, num_heads, dropout=attn_drop, batch_first=True)

    def forward(
        self,
        query: Tensor,
        query_pos: Tensor | None = None,
        key: Tensor | None = None,
        key_pos: Tensor | None = None,
        key_padding_mask: Tensor | None = None,
    ) -> Tensor:
        """query (B, P, C), query_pos (B, P, C) | None, key (B, K, C) | None (self-attention),
        key_pos (B, K, C) | None, key_padding_mask (B, K) bool (True = ignored) -> (B, P, C)."""
        q = query if query_pos is None else query + query_pos
        if key is None:
            k, value = q, query
        else:
            k, value = (key if key_pos is None else key + key_pos), key
        out = self.attn(q, k, value, key_padding_mask=key_padding_mask, need_weights=False)[0]
        return self.residual(query, out)
