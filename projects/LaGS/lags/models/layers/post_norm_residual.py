"""The post-norm residual every op of the released encoder transformer shares."""

from __future__ import annotations

from mmengine.model import BaseModule
from torch import Tensor, nn


class PostNormResidual(BaseModule):
    """Base of the released encoder's ops: ``norm(x + dropout(branch(x)))``.

    A subclass builds its branch after this constructor and ends its ``forward`` with
    :meth:`residual`; ``drop`` and ``norm`` are the released ops' ``<op>.norm.*`` parameters (the
    dropout has none). With ``num_heads`` the branch is multi-head: ``embed_dims`` must divide into
    the heads and :meth:`split_heads` reshapes its tokens.

    Args:
        embed_dims (int): C.
        dropout (float): dropout of the residual branch (off in eval).
        num_heads (int | None): heads of a multi-head branch, None for a branch without heads.
    """

    def __init__(
        self, embed_dims: int, dropout: float, num_heads: int | None = None, init_cfg: dict | None = None
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        if num_heads is not None and embed_dims % num_heads:
            raise ValueError(f'{type(self).__name__}: embed_dims {embed_dims} % num_heads {num_heads} != 0')
        self.embed_dims = embed_dims
        self.num_heads = num_heads
        self.drop = nn.Dropout(dropout)
        self.norm = nn.LayerNorm(embed_dims)

    def residual(self, x: Tensor, branch: Tensor) -> Tensor:
        """x, branch (..., C) -> ``norm(x + dropout(branch))`` (..., C)."""
        return self.norm(x + self.drop(branch))

    def split_heads(self, x: Tensor) -> Tensor:
        """(B, L, C) -> (B, heads, L, C / heads)."""
        bsz, length, dims = x.shape
        return x.view(bsz, length, self.num_heads, dims // self.num_heads).transpose(1, 2)
