"""Gaussian decoding (stage 11): latent point features -> Gaussian parameters."""

import math
from collections.abc import Mapping, Sequence

import torch
from mmdet.models.layers import inverse_sigmoid
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor, nn

from ...structures import GridSpec
from ..layers.query_mlp import LaGSQueryMLP

#: Coordinate frames of ``coords``: metres in the grid frame, or [0, 1] over the grid range.
COORD_FRAMES = ('metres', 'unit')
#: Split of the geometry decoder's output: centre offset, scale, quaternion (w, x, y, z), opacity.
GEOMETRY_SPLIT = (3, 3, 4, 1)


@MODELS.register_module()
class GaussianDecodingHead(BaseModule):
    """Decode each refined point (q_i, c_i) into a Gaussian.

    * centre: ``mu = min + (max - min) * sigmoid(delta + inverse_sigmoid(c01))``, so a zero offset
      keeps the voxel centre and the centre never leaves the grid range;
    * scale (standard deviations, metres): ``s_min + (s_max - s_min) * sigmoid(.)`` per axis;
    * rotation: unit quaternion (w, x, y, z) (the order :func:`lags.ops.gaussian_splat` expects and the
      released model's ``quaternion_to_rotation_matrix`` reads; no sign canonicalisation);
    * opacity: ``sigmoid(.)``;
    * feature e_i (``feat_channels``) that the splat aggregates;
    * auxiliary semantic logits over ``num_sem_classes`` (the occupied classes; free space is
      ``1 - occupancy``, see :class:`GaussianSemanticLoss`).

    The released layout: three MLPs of ``num_hidden_layers`` hidden layers
    (:class:`~lags.models.layers.LaGSQueryMLP`): ``semantic_decoder`` (LayerNorm;
    -> ``num_sem_classes``, last bias at the prior ``semantic_prior``), ``geometry_decoder`` (no
    norm; -> 11 = offset 3, scale 3, quaternion 4, opacity 1) and ``feature_decoder`` (LayerNorm;
    -> ``feat_channels``).

    Args:
        grid (GridSpec | Mapping): the voxel grid whose range bounds the centres.
        embed_dims (int): C of the query.
        feat_channels (int): channels of e_i (paper: 256).
        num_sem_classes (int): semantic logits per Gaussian (nuScenes: 17 non-free classes; Waymo 15).
        scale_range (Sequence[float]): (s_min, s_max) metres (paper: fine 0.1-1.5, coarse 1.0-3.0).
        num_hidden_layers (int): hidden layers of each decoder MLP (released: 2).
        semantic_prior (float | None): the last semantic bias starts at ``-log((1 - p) / p)``
            (released: 0.01); None keeps PyTorch's default initialisation.
        coord_frame (str): what ``coords`` holds: ``'metres'`` (default; the encoder's sampled voxel
            centres) in the grid frame, or ``'unit'``: [0, 1] over the grid range (the released
            model's query coordinates, as its Gaussian-head fixtures give them).
        range_in_float32 (bool): build the grid range in float32 and cast it to the dtype of ``coords``
            (default; what the float32 model and the released code, whose range tensor is float32,
            compute); False: build it in the dtype of ``coords`` (a float64 run then sees 5.4, not
            float32(5.4)).
    """

    def __init__(
        self,
        grid: GridSpec | Mapping,
        embed_dims: int = 256,
        feat_channels: int = 256,
        num_sem_classes: int = 17,
        scale_range: Sequence[float] = (0.1, 1.5),
        num_hidden_layers: int = 2,
        semantic_prior: float | None = 0.01,
        coord_frame: str = 'metres',
        range_in_float32: bool = True,
        init_cfg: dict | None = None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        if len(scale_range) != 2 or not 0 < scale_range[0] < scale_range[1]:
            raise ValueError(f'scale_range must be (s_min, s_max) with 0 < s_min < s_max, got {scale_range}')
        if coord_frame not in COORD_FRAMES:
            raise ValueError(f'coord_frame must be one of {COORD_FRAMES}, got {coord_frame!r}')
        if semantic_prior is not None and not 0 < semantic_prior < 1:
            raise ValueError(f'semantic_prior must be in (0, 1) or None, got {semantic_prior}')
        self.scale_range = (float(scale_range[0]), float(scale_range[1]))
        self.grid = GridSpec.coerce(grid)
        self.coord_frame = coord_frame
        self.range_in_float32 = bool(range_in_float32)
        if num_hidden_layers < 0:
            raise ValueError(f'GaussianDecodingHead: num_hidden_layers must be >= 0, got {num_hidden_layers}')
        self.semantic_decoder = LaGSQueryMLP(embed_dims, num_sem_classes, num_hidden_layers, True)
        self.geometry_decoder = LaGSQueryMLP(embed_dims, sum(GEOMETRY_SPLIT), num_hidden_layers, False)
        self.feature_decoder = LaGSQueryMLP(embed_dims, feat_channels, num_hidden_layers, True)
        if semantic_prior is not None:
            bias = -math.log((1.0 - semantic_prior) / semantic_prior)
            nn.init.constant_(self.semantic_decoder[-1].bias, bias)

    def raw_outputs(self, query: Tensor, feature_query: Tensor | None = None) -> dict[str, Tensor]:
        """The undecoded outputs: ``offset`` (B, G, 3), ``scale`` (B, G, 3) and ``rotation`` (B, G, 4)
        pre-activation, ``opacity`` (B, G, 1) logit, ``features`` and ``semantic_logits``."""
        offset, scale, rotation, opacity = self.geometry_decoder(query).split(GEOMETRY_SPLIT, dim=-1)
        return dict(
            offset=offset,
            scale=scale,
            rotation=rotation,
            opacity=opacity,
            features=self.feature_decoder(query if feature_query is None else feature_query),
            semantic_logits=self.semantic_decoder(query),
        )

    def forward(
        self, query: Tensor, coords: Tensor, feature_query: Tensor | None = None
    ) -> dict[str, Tensor]:
        """Decode.

        Args:
            query (Tensor): (B, G, C) refined features; geometry and logits are decoded from it.
            coords (Tensor): (B, G, 3) voxel-centre coordinates (x, y, z): metres in the grid frame, or
                [0, 1] over the grid range with ``coord_frame='unit'``.
            feature_query (Tensor | None): (B, G, C) features to decode e_i from (the released model:
                the last encoder layer, while ``query`` is the penultimate one); None: ``query``.

        Returns:
            dict[str, Tensor]: ``means`` (B, G, 3) m in the grid frame, ``scales`` (B, G, 3) m,
            ``rotations`` (B, G, 4) unit (w, x, y, z), ``opacities`` (B, G), ``features``
            (B, G, feat_channels), ``semantic_logits`` (B, G, num_sem_classes).
        """
        if coords.shape[-1] != 3 or coords.shape[:-1] != query.shape[:-1]:
            raise ValueError(
                f'coords must be (B, G, 3) matching query (B, G, C) = {tuple(query.shape)}, '
                f'got {tuple(coords.shape)}'
            )
        if feature_query is not None and feature_query.shape != query.shape:
            raise ValueError(
                f'feature_query must have the shape of query {tuple(query.shape)}, '
                f'got {tuple(feature_query.shape)}'
            )
        raw = self.raw_outputs(query, feature_query)
        # By default the range in float32, then cast to the dtype of ``coords`` (the float32 model's
        # numbers).
        range_dtype = torch.float32 if self.range_in_float32 else coords.dtype
        lo = self.grid.min_tensor(coords.device, range_dtype).to(coords)
        size = self.grid.size_tensor(coords.device, range_dtype).to(coords)
        c01 = coords if self.coord_frame == 'unit' else (coords - lo) / size
        means = lo + size * torch.sigmoid(raw['offset'].to(coords) + inverse_sigmoid(c01.clamp(0.0, 1.0)))
        s_min, s_max = self.scale_range
        return dict(
            means=means,
            scales=s_min + (s_max - s_min) * torch.sigmoid(raw['scale']),
            rotations=nn.functional.normalize(raw['rotation'], dim=-1),
            opacities=torch.sigmoid(raw['opacity']).squeeze(-1),
            features=raw['features'],
            semantic_logits=raw['semantic_logits'],
        )
