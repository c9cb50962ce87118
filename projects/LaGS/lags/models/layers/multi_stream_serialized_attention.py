"""Serialized multi-level self-attention (SMSA) over several Gaussian streams at once, with per-stream
projections: the released encoder's cross-stream op, registered under the design's name ``SMSALayer``."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from mmdet3d.registry import MODELS
from torch import Tensor, nn

from ...ops.serialize import serialize
from ...ops.window_attention import sliding_window_attention
from .post_norm_residual import PostNormResidual


@MODELS.register_module()
class SMSALayer(PostNormResidual):
    """All streams' tokens, concatenated in stream order, sorted along a space-filling curve,
    window-attended, restored and split.

    Per stream s with tokens x_s, position embedding p_s and learned stream embedding e_s:
    ``y_s = x_s + e_s``; ``q, k = q_proj[s](y_s + p_s), k_proj[s](y_s + p_s)``, ``v = v_proj[s](y_s)``;
    the concatenation is ordered by the curve code of its coordinates (stable sort: ties keep the
    concatenation order), every token attends to ``|i - j| <= window // 2`` of that order, and the
    result, back in the input order, gives ``norm(y_s + dropout(out_proj[s](.)))`` with one
    LayerNorm shared by the streams.

    The curve code: the coordinates are mapped by ``(c - lo) / (hi - lo)`` with
    ``coord_range = (lo, hi)``, clamped to [0, 1], multiplied by ``2**depth - 1`` and truncated. The
    released model passes [0, 1]-normalised coordinates with ``coord_range`` = the voxel range in
    metres (so only a few codes occur); keep that to match it, or pass ``coord_range=(0, 0, 0, 1, 1, 1)``
    for the evident intent.

    Args:
        embed_dims (int): C.
        num_heads (int): heads.
        stream_names (Sequence[str]): the streams, in concatenation (and embedding-row) order.
        window (int): band width (released: 1024).
        coord_range (Sequence[float]): (x_min, y_min, z_min, x_max, y_max, z_max) of the coordinates'
            normalisation before quantisation.
        serialize_depth (int): bits per axis of the curve (released: 8).
        serialize_order (str): curve (:func:`lags.ops.serialize.serialize`).
        dropout (float): dropout of the residual branch (off in eval).
    """

    def __init__(
        self,
        embed_dims: int = 256,
        num_heads: int = 8,
        stream_names: Sequence[str] = ('coarse', 'fine'),
        window: int = 1024,
        coord_range: Sequence[float] = (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4),
        serialize_depth: int = 8,
        serialize_order: str = 'hilbert',
        dropout: float = 0.1,
        init_cfg=None,
    ) -> None:
        super().__init__(embed_dims, dropout, num_heads, init_cfg=init_cfg)
        self.stream_names = tuple(str(s) for s in stream_names)
        if len(set(self.stream_names)) != len(self.stream_names) or not self.stream_names:
            raise ValueError(f'SMSALayer: stream_names must be unique and non-empty, got {stream_names}')
        self.window = window
        self.coord_range = tuple(float(v) for v in coord_range)
        # float32 like the released model's buffer (the quantisation sees the rounded bounds).
        self.register_buffer(
            'coord_range_f32', torch.tensor(self.coord_range, dtype=torch.float32), persistent=False
        )
        self.serialize_depth = serialize_depth
        self.serialize_order = serialize_order
        self.stream_embeds = nn.Embedding(len(self.stream_names), embed_dims)

        def per_stream() -> nn.ModuleDict:
            return nn.ModuleDict({s: nn.Linear(embed_dims, embed_dims) for s in self.stream_names})

        self.q_proj, self.k_proj, self.v_proj, self.out_proj = (
            per_stream(),
            per_stream(),
            per_stream(),
            per_stream(),
        )

    def serialization_codes(self, coords: Tensor) -> Tensor:
        """(B, L, 3) coordinates -> (B, L) int64 curve codes."""
        box = self.coord_range_f32.float()
        lo, hi = box[:3], box[3:]
        unit = ((coords - lo) / (hi - lo)).clamp(0.0, 1.0)
        cells = (unit * ((1 << self.serialize_depth) - 1)).long()
        codes = serialize(cells.reshape(-1, 3), self.serialize_depth, self.serialize_order)
        return codes.view(coords.shape[:-1])

    def forward(
        self, queries: Sequence[Tensor], query_pos: Sequence[Tensor | None], coords: Sequence[Tensor]
    ) -> list[Tensor]:
        """queries / query_pos / coords: one per stream in ``stream_names`` order, (B, L_s, C),
        (B, L_s, C) or None, (B, L_s, 3) -> the updated queries, (B, L_s, C) each."""
        if not len(queries) == len(query_pos) == len(coords) == len(self.stream_names):
            raise ValueError(
                f'SMSALayer: expected {len(self.stream_names)} streams {self.stream_names}, got '
                f'{len(queries)} queries, {len(query_pos)} pos, {len(coords)} coords'
            )
        embedded, qs, ks, vs = [], [], [], []
        for idx, (name, x, pos) in enumerate(zip(self.stream_names, queries, query_pos)):
            y = x + self.stream_embeds.weight[idx]
            with_pos = y if pos is None else y + pos
            embedded.append(y)
            qs.append(self.q_proj[name](with_pos))
            ks.append(self.k_proj[name](with_pos))
            vs.append(self.v_proj[name](y))
        q, k, v = (torch.cat(t, 1) for t in (qs, ks, vs))
        order = torch.argsort(self.serialization_codes(torch.cat(list(coords), 1)), dim=1, stable=True)
        gather = order[..., None].expand(-1, -1, q.shape[-1])
        q, k, v = (t.gather(1, gather) for t in (q, k, v))
        out = sliding_window_attention(
            self.split_heads(q), self.split_heads(k), self.split_heads(v), self.window
        )
        out = out.transpose(1, 2).reshape(q.shape)
        out = torch.empty_like(out).scatter_(1, gather, out)  # back to the concatenation order
        results = []
        for name, y, part in zip(self.stream_names, embedded, out.split([y.shape[1] for y in embedded], 1)):
            results.append(self.residual(y, self.out_proj[name](part)))
        return results
