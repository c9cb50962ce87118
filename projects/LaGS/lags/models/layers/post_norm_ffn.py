"""Feed-forward block with a post-norm residual (the released encoder's FFN op)."""

from __future__ import annotations

from mmdet3d.registry import MODELS
from torch import Tensor, nn

from .post_norm_residual import PostNormResidual


@MODELS.register_module()
class LaGSPostNormFFN(PostNormResidual):
    """``norm(x + dropout(fc_out(dropout(relu(fc_in(x))))))``, x (..., C) -> (..., C).

    Args:
        embed_dims (int): C.
        hidden_dims (int): width of the hidden layer (released: 512).
        dropout (float): dropout after the activation and after ``fc_out`` (off in eval).
    """

    def __init__(
        self, embed_dims: int = 256, hidden_dims: int = 512, dropout: float = 0.1, init_cfg=None
    ) -> None:
        super().__init__(embed_dims, dropout, init_cfg=init_cfg)
        self.fc_in = nn.Linear(embed_dims, hidden_dims)
        self.act = nn.ReLU(inplace=True)
        self.fc_out = nn.Linear(hidden_dims, embed_dims)

    def forward(self, x: Tensor) -> Tensor:
        return self.residual(x, self.fc_out(self.drop(self.act(self.fc_in(x)))))
