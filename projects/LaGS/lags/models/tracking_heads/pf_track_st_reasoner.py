"""The released LaGS ST-Refiner: PF-Track's spatio-temporal reasoner as LaGS configures it.

Written from the PF-Track paper (Pang et al., CVPR 2023) and the released checkpoint's structure;
this is the block the authors' stage-2 (``f3``) checkpoints hold under ``st_reasoner.``. Per frame,
for the N track queries whose newest history slot is filled:

1. **history temporal reasoning**: each track's current query (one token) attends to its own H-slot
   memory (oldest first, the current frame last); queries and memory carry a learned embedding of
   the slot's time stamp;
2. **history spatial reasoning**: all those tracks form one sequence and attend to each other, with
   the decoder's query positional embedding as position;
3. **refinement**: a class MLP gives new logits and a box MLP a new 10-value box code whose centre
   entries move the reference point in logit space (``sigmoid(delta + logit(ref))``);
4. **future reasoning**: F zero queries (time stamps H..H+F-1 of an H+F-slot clock) read every
   track's memory (clock stamps 0..H-1) and a motion MLP predicts each future step's metric motion.

Each reasoning stage is a stack of post-norm DETR decoder layers (mmdet's): self-attention (never
masked), cross-attention to the memory (empty slots masked), FFN.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from mmdet.models.layers import DetrTransformerDecoderLayer
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor, nn

from ..layers.query_mlp import LaGSQueryMLP
from ..task_modules.released_box_coder import RELEASED_CODE_SIZE, ReleasedBoxCoder

#: The time stamps are a float32 ``arange`` up to 1 + this (so that 1 itself is included).
_STAMP_END_SLACK = 1e-5


def time_stamp_encoding(num_steps: int, num_feats: int, like: Tensor, temperature: float = 10000.0) -> Tensor:
    """Sine encoding of ``num_steps`` evenly spaced time stamps in [0, 1].

    Stamp ``t_i = i / (num_steps - 1)``; channel pair k holds ``sin, cos`` of
    ``2 pi t / temperature**(2k / num_feats)`` (interleaved). Computed in float32 whatever ``like``'s
    dtype (as the released model does; a float64 run therefore matches it only to float32 precision
    here), then cast to ``like``'s dtype.

    Args:
        num_steps: T >= 2 stamps.
        num_feats: channels (even).
        like: tensor whose dtype / device the result takes.
        temperature: wavelength base.

    Returns:
        (T, num_feats).
    """
    if num_steps < 2 or num_feats % 2:
        raise ValueError(
            f'time_stamp_encoding needs num_steps >= 2 and even num_feats, got {num_steps}, {num_feats}'
        )
    f32 = dict(dtype=torch.float32, device=like.device)
    stamps = torch.arange(0.0, 1.0 + _STAMP_END_SLACK, 1.0 / (num_steps - 1), **f32)[:num_steps]
    pair = torch.arange(num_feats // 2, **f32)
    wavelengths = temperature ** (2.0 * pair / num_feats)
    angles = (stamps * (2.0 * math.pi))[:, None] / wavelengths  # (T, F/2)
    return torch.stack([angles.sin(), angles.cos()], -1).flatten(-2).to(like.dtype)


@dataclass(frozen=True)
class STReasonerOutput:
    """What :class:`PFTrackSTReasoner` computes for N tracks (V of them with a current slot).

    Attributes:
        history_time_pos: (N, H, C) time embedding of the history slots.
        temporal: (V, 1, C) output of the history temporal transformer.
        spatial: (1, V, C) output of the spatial transformer.
        query: (N, C) refined queries (rows without a current slot unchanged).
        memory: (N, H, C) the memory with the refined query in the newest slot of the V rows.
        cls_logits: (N, K) refined logits (input logits where not refined).
        scores: (N,) max sigmoid of ``cls_logits``.
        ref_points: (N, 3) refined reference points, normalised over ``pc_range``.
        box_code: (N, code) refined box codes, centre entries in metres (input codes where not refined).
        future_query: (N, F, C) output of the future transformer.
        motion: (N, F, motion_dims) predicted per-step motion, metres.
        refined: (N,) bool, the V rows.
    """

    history_time_pos: Tensor
    temporal: Tensor
    spatial: Tensor
    query: Tensor
    memory: Tensor
    cls_logits: Tensor
    scores: Tensor
    ref_points: Tensor
    box_code: Tensor
    future_query: Tensor
    motion: Tensor
    refined: Tensor


@MODELS.register_module()
class PFTrackSTReasoner(BaseModule):
    """PF-Track's spatio-temporal reasoner in the released LaGS configuration.

    Args:
        embed_dims: C of the queries (released: 256).
        num_heads: attention heads of every layer (8).
        ffn_dims: hidden width of the FFNs (1024).
        num_history_layers: decoder layers of the history temporal and the spatial transformer (2).
        num_future_layers: decoder layers of the future transformer (2).
        num_history: H memory slots, the current frame included (3).
        num_future: F predicted steps (8).
        num_classes: K refined class logits (nuScenes 10, Waymo 3).
        pc_range: [x0, y0, z0, x1, y1, z1] metres over which reference points are normalised: the
            box range of the released box code (:class:`~lags.models.task_modules.ReleasedBoxCoder`,
            whose layout the box branch regresses); no default (``model.box_range``).
        code_size: box code length; must be the released code's (10).
        motion_dims: values predicted per future step (3: metric x, y, z motion).
        num_reg_fcs: hidden (Linear, LayerNorm, ReLU) blocks of the class / box / motion MLPs (2).
        time_temperature: wavelength base of the time-stamp encoding.
        ref_eps: clamp of the reference-point logit.
        dropout: dropout of the attention weights, attention outputs and FFNs (released: 0.1).
    """

    def __init__(
        self,
        pc_range: Sequence[float],
        embed_dims: int = 256,
        num_heads: int = 8,
        ffn_dims: int = 1024,
        num_history_layers: int = 2,
        num_future_layers: int = 2,
        num_history: int = 3,
        num_future: int = 8,
        num_classes: int = 10,
        code_size: int = RELEASED_CODE_SIZE,
        motion_dims: int = 3,
        num_reg_fcs: int = 2,
        time_temperature: float = 10000.0,
        ref_eps: float = 1e-5,
        dropout: float = 0.1,
        init_cfg: dict | None = None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        if num_history < 2 or num_future < 1 or min(num_history_layers, num_future_layers) < 1:
            raise ValueError(
                'PFTrackSTReasoner needs num_history >= 2, num_future >= 1 and >= 1 layer per transformer, '
                f'got {num_history}, {num_future}, {num_history_layers}, {num_future_layers}'
            )
        if code_size != RELEASED_CODE_SIZE:
            raise ValueError(
                f'PFTrackSTReasoner regresses the released {RELEASED_CODE_SIZE}-value box code, '
                f'got code_size={code_size}'
            )
        self.box_coder = ReleasedBoxCoder(pc_range)
        self.embed_dims = embed_dims
        self.num_history = num_history
        self.num_future = num_future
        self.num_classes = num_classes
        self.code_size = code_size
        self.motion_dims = motion_dims
        self.pc_range = self.box_coder.box_range
        self.time_temperature = time_temperature
        self.ref_eps = ref_eps

        def stack(num_layers: int) -> nn.ModuleList:
            attn = dict(embed_dims=embed_dims, num_heads=num_heads, attn_drop=dropout, batch_first=True)
            return nn.ModuleList(
                DetrTransformerDecoderLayer(
                    self_attn_cfg=dict(attn, proj_drop=dropout),
                    cross_attn_cfg=dict(attn, proj_drop=dropout),
                    ffn_cfg=dict(
                        embed_dims=embed_dims,
                        feedforward_channels=ffn_dims,
                        num_fcs=2,
                        ffn_drop=dropout,
                        act_cfg=dict(type='ReLU', inplace=True),
                    ),
                )
                for _ in range(num_layers)
            )

        self.history_temporal = stack(num_history_layers)
        self.history_spatial = stack(num_history_layers)
        self.future_temporal = stack(num_future_layers)
        self.cls_branch = LaGSQueryMLP(embed_dims, num_classes, num_reg_fcs, with_norm=True)
        self.box_branch = LaGSQueryMLP(embed_dims, code_size, num_reg_fcs, with_norm=True)
        self.motion_branch = LaGSQueryMLP(embed_dims, motion_dims, num_reg_fcs, with_norm=True)
        self.time_mlp = nn.Sequential(
            nn.Linear(embed_dims, embed_dims), nn.ReLU(), nn.Linear(embed_dims, embed_dims)
        )

    def init_weights(self) -> None:
        super().init_weights()
        if self.init_cfg is None:  # as the released model: Xavier on matrices, zero biases
            for m in self.modules():
                if isinstance(m, nn.Linear):
                    nn.init.xavier_uniform_(m.weight)
                    nn.init.zeros_(m.bias)

    @staticmethod
    def _run(
        layers: nn.ModuleList,
        query: Tensor,
        query_pos: Tensor,
        memory: Tensor,
        memory_pos: Tensor,
        memory_pad: Tensor | None,
    ) -> Tensor:
        for layer in layers:
            query = layer(
                query,
                key=memory,
                value=memory,
                query_pos=query_pos,
                key_pos=memory_pos,
                key_padding_mask=memory_pad,
            )
        return query

    def time_embedding(self, num_steps: int, like: Tensor) -> Tensor:
        """(T, C) learned embedding of a T-stamp clock over [0, 1]."""
        return self.time_mlp(time_stamp_encoding(num_steps, self.embed_dims, like, self.time_temperature))

    def forward(
        self,
        query: Tensor,
        query_pos: Tensor,
        ref_points: Tensor,
        memory: Tensor,
        memory_pad: Tensor,
        cls_logits: Tensor | None = None,
        box_code: Tensor | None = None,
    ) -> STReasonerOutput:
        """History and future reasoning over one sample's N tracks.

        Args:
            query: (N, C) current queries (the decoder's output).
            query_pos: (N, C) their positional embedding (the decoder's query position).
            ref_points: (N, 3) their reference points, normalised over ``pc_range``.
            memory: (N, H, C) query history, oldest first, the current query in the last slot.
            memory_pad: (N, H) bool, True = empty slot. Only rows whose last slot is filled are
                refined; the cross-attention ignores empty slots, the self-attention sees all.
            cls_logits / box_code: (N, K) / (N, code) values kept for rows that are not refined
                (zeros when omitted).

        Returns:
            :class:`STReasonerOutput`.
        """
        num, chans = query.shape
        hist, fut = self.num_history, self.num_future
        if (
            memory.shape != (num, hist, chans)
            or memory_pad.shape != (num, hist)
            or ref_points.shape != (num, 3)
        ):
            raise ValueError(
                f'PFTrackSTReasoner expects query (N, C), ref_points (N, 3), memory (N, {hist}, C) and '
                f'memory_pad (N, {hist}) with C = {self.embed_dims}; got {tuple(query.shape)}, '
                f'{tuple(ref_points.shape)}, {tuple(memory.shape)}, {tuple(memory_pad.shape)}'
            )
        if query_pos.shape != query.shape or chans != self.embed_dims:
            raise ValueError(
                f'query_pos must match query {tuple(query.shape)} (C = {self.embed_dims}), got '
                f'{tuple(query_pos.shape)}'
            )
        memory_pad = memory_pad.bool()
        cls_logits = query.new_zeros(num, self.num_classes) if cls_logits is None else cls_logits
        box_code = query.new_zeros(num, self.code_size) if box_code is None else box_code

        # 1-2. history: per-track temporal attention, then all refined tracks as one sequence.
        refined = ~memory_pad[:, -1]
        rows = refined.nonzero().squeeze(1)
        hist_pos = self.time_embedding(hist, query)  # (H, C)
        mem_v, pad_v = memory[rows], memory_pad[rows]
        hist_pos_v = hist_pos.expand(len(rows), hist, chans)
        temporal = self._run(
            self.history_temporal, query[rows, None], hist_pos_v[:, -1:], mem_v, hist_pos_v, pad_v
        )  # (V, 1, C)
        seq, seq_pos = temporal.transpose(0, 1), query_pos[rows][None]
        spatial = self._run(self.history_spatial, seq, seq_pos, seq, seq_pos, None)  # (1, V, C)
        new_query = spatial[0]
        query_out = query.index_copy(0, rows, new_query)
        memory_out = memory.clone()
        memory_out[rows, -1] = new_query.detach()

        # 3. refinement of class and box.
        logits_v = self.cls_branch(new_query)
        code_v, ref_v = self.box_coder.refine_centre(
            self.box_branch(new_query), ref_points[rows], self.ref_eps
        )
        cls_out = cls_logits.index_copy(0, rows, logits_v.to(cls_logits.dtype))

        # 4. future: zero queries on the later stamps of an (H + F)-stamp clock read every memory.
        clock = self.time_embedding(hist + fut, query)  # (H + F, C)
        fut_pos = clock[hist:].expand(num, fut, chans)
        mem_pos = clock[:hist].expand(num, hist, chans)
        future = self._run(
            self.future_temporal, torch.zeros_like(fut_pos), fut_pos, memory_out, mem_pos, memory_pad
        )
        return STReasonerOutput(
            history_time_pos=hist_pos.expand(num, hist, chans),
            temporal=temporal,
            spatial=spatial,
            query=query_out,
            memory=memory_out,
            cls_logits=cls_out,
            scores=cls_out.sigmoid().amax(-1),
            ref_points=ref_points.index_copy(0, rows, ref_v.to(ref_points.dtype)),
            box_code=box_code.index_copy(0, rows, code_v.to(box_code.dtype)),
            future_query=future,
            motion=self.motion_branch(future),
            refined=refined,
        )
