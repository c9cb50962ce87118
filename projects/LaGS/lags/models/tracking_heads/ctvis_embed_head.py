"""The association-embedding head of the CTVIS baseline (Ying et al., ICCV 2023), written from its
paper: an MLP on the decoded instance queries, trained contrastively on clips
(:class:`~lags.models.losses.CTVISContrastiveLoss`) and read by
:class:`~lags.models.trackers.LaGSCTVISAssociator` at inference.
"""

from __future__ import annotations

from mmdet.models.layers import MLP
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor


@MODELS.register_module()
class CTVISEmbedHead(BaseModule):
    """The association-embedding head CTVIS trains contrastively: an MLP on the decoded queries.

    Args:
        embed_dims: C of the decoder's instance queries (the detector fills it in).
        hidden_dims / out_dims: widths of the hidden and the output layer.
        num_layers: linear layers of the MLP (ReLU between them).
    """

    def __init__(
        self, embed_dims: int, hidden_dims: int = 256, out_dims: int = 256, num_layers: int = 2, init_cfg=None
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        self.mlp = MLP(embed_dims, hidden_dims, out_dims, num_layers)

    def forward(self, queries: Tensor) -> Tensor:
        """(..., C) decoded queries -> (..., out_dims) association embeddings."""
        return self.mlp(queries)
