"""Lifting of sampled voxel features to the latent Gaussian queries' width."""

from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor, nn


@MODELS.register_module()
class GaussianQueryProjection(BaseModule):
    """Two-layer MLP ``Linear(in_channels -> hidden) -> ReLU -> Linear(hidden -> embed_dims)`` applied
    to each sampled voxel feature (the released model's ``gaussian_pyramid_projs.<stream>``).

    Args:
        in_channels (int): C_in of the pyramid level the stream samples (released: coarse 96, fine 32).
        embed_dims (int): width of the queries (released: 256).
        hidden_dims (int | None): hidden width; None: ``embed_dims``.
    """

    def __init__(
        self,
        in_channels: int,
        embed_dims: int = 256,
        hidden_dims: int | None = None,
        init_cfg: dict | None = None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        hidden_dims = embed_dims if hidden_dims is None else hidden_dims
        if min(in_channels, embed_dims, hidden_dims) < 1:
            raise ValueError(
                f'in_channels, embed_dims and hidden_dims must be >= 1, '
                f'got {in_channels}, {embed_dims}, {hidden_dims}'
            )
        self.in_channels = in_channels
        self.layers = nn.Sequential(
            nn.Linear(in_channels, hidden_dims), nn.ReLU(), nn.Linear(hidden_dims, embed_dims)
        )

    def forward(self, feats: Tensor) -> Tensor:
        """(B, P, C_in) sampled voxel features -> (B, P, embed_dims) queries."""
        if feats.shape[-1] != self.in_channels:
            raise ValueError(
                f'GaussianQueryProjection: expected (..., {self.in_channels}) features, '
                f'got {tuple(feats.shape)}'
            )
        return self.layers(feats)
