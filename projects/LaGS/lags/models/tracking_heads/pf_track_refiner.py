"""The ST-Refiner of LaGS (stage 16): PF-Track's spatio-temporal reasoner as the release configures it.

Written from the PF-Track paper (Pang et al., CVPR 2023) and the released checkpoint's structure;
the learned parts are the block the authors' stage-2 (``f3``) checkpoints hold under
``st_reasoner.``. Per frame, for the N queries (tracks and new detections) whose newest history slot
is filled:

1. **history temporal reasoning**: each query's current feature (one token) attends to its own
   H-slot memory (oldest first, the current frame last); queries and memory carry a learned
   embedding of the slot's time stamp;
2. **history spatial reasoning**: all those queries form one sequence and attend to each other, with
   the decoder's query positional embedding as position;
3. **refinement**: a class MLP gives new logits and a box MLP a new 10-value box code (the released
   code) whose centre entries move the reference point in logit space (``sigmoid(delta + logit(ref))``);
4. **future reasoning**: F zero queries (time stamps H..H+F-1 of an H+F-slot clock) read every
   query's memory (clock stamps 0..H-1) and a motion MLP predicts each future step's metric xyz
   motion. The tracker moves reference points by the first step and coasts an unrecorded track
   along the remaining ones.

Each reasoning stage is a stack of post-norm DETR decoder layers (mmdet's): self-attention (never
masked), cross-attention to the memory (empty slots masked), FFN.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from mmdet.models.layers import DetrTransformerDecoderLayer
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor, nn

from ...structures import GridSpec, LaGSTrackInstances
from ..layers.query_mlp import LaGSQueryMLP
from ..task_modules.released_box_coder import RELEASED_CODE_SIZE, ReleasedBoxCoder, released_code_to_boxes

#: The time stamps are a float32 ``arange`` up to 1 + this (so that 1 itself is included).
_STAMP_END_SLACK = 1e-5
#: Values predicted per future step: metric x, y, z motion (``LaGSTrackInstances.future_motion``).
_MOTION_DIMS = 3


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
    """What :meth:`PFTrackRefiner.reason` computes for N queries (V of them with a current slot).

    Attributes:
        history_time_pos: (N, H, C) time embedding of the history slots.
        temporal: (V, 1, C) output of the history temporal transformer.
        spatial: (1, V, C) output of the spatial transformer.
        query: (N, C) refined queries (rows without a current slot unchanged).
        memory: (N, H, C) the memory with the refined query in the newest slot of the V rows.
        cls_logits: (N, K) refined logits (input logits where not refined).
        scores: (N,) max sigmoid of ``cls_logits``.
        ref_points: (N, 3) refined reference points, normalised over ``pc_range``.
        box_code: (N, 10) refined released box codes, centre entries in metres (input codes where not
            refined).
        future_query: (N, F, C) output of the future transformer.
        motion: (N, F, 3) predicted per-step xyz motion, metres.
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
class PFTrackRefiner(BaseModule):
    """History and future reasoning over the queries of one sample (the released ST-Refiner).

    The learned parts sit under ``reasoner`` (``refiner.reasoner.*`` in the detector), grouped as the
    released checkpoint's ``st_reasoner.`` block, which :func:`lags.release.st_reasoner.convert_st_reasoner`
    maps onto them one to one.

    Args:
        grid: the voxel grid (``GridSpec`` or its config dict); the track instances' reference points
            are normalised over its range.
        pc_range: [x0, y0, z0, x1, y1, z1] metres (grid frame): the box range of the released box code
            (:class:`~lags.models.task_modules.ReleasedBoxCoder`), over which the reasoner normalises
            reference points; the detector hands it ``model.box_range`` (the release's configs:
            [-51.2, -51.2, -1, 51.2, 51.2, 5.4]). Required unless ``enabled=False``.
        embed_dims: C of the queries (released: 256).
        num_heads: attention heads of every layer (8).
        ffn_dims: hidden width of the FFNs (1024).
        num_history: H memory slots, the current frame included (3).
        num_future: F predicted frame steps (8).
        num_history_layers: decoder layers of the history temporal and the spatial transformer (2).
        num_future_layers: decoder layers of the future transformer (2).
        num_classes: K thing classes of the class branch (nuScenes 10, Waymo 3).
        num_reg_fcs: hidden (Linear, LayerNorm, ReLU) blocks of the class / box / motion MLPs (2).
        dropout: dropout of the attention weights, attention outputs and FFNs (0.1).
        time_temperature: wavelength base of the time-stamp encoding (10000).
        ref_eps: clamp of the reference-point logit (1e-5).
        enabled: False switches the refiner off (the paper's refiner ablation): no parameters,
            ``forward`` returns its input unchanged and no future is predicted, so tracks stay where
            they were last recorded.
        identity_start: a fresh refiner starts as the identity on the decoder's outputs: the refined
            class logits are the decoder's logits plus the class branch's output, and the last
            layers of the class, box and motion branches start at zero (no score changed, no
            reference point moved, no motion predicted). Released (paper configs): False, the class
            branch predicts the logits itself and every branch starts Xavier-random (same parameters
            either way). The CPU smoke model sets True: its short stage 2 cannot train a fresh class
            branch above the tracker's 0.4 record threshold (measured: no track is recorded after 72
            or 288 iterations), and a fresh box / motion branch moves every track's reference point
            by metres each frame, so the propagated queries lose their objects (docs/tracking.md).
    """

    def __init__(
        self,
        grid: GridSpec | Mapping,
        pc_range: Sequence[float] | None = None,
        embed_dims: int = 256,
        num_heads: int = 8,
        ffn_dims: int = 1024,
        num_history: int = 3,
        num_future: int = 8,
        num_history_layers: int = 2,
        num_future_layers: int = 2,
        num_classes: int = 10,
        num_reg_fcs: int = 2,
        dropout: float = 0.1,
        time_temperature: float = 10000.0,
        ref_eps: float = 1e-5,
        enabled: bool = True,
        identity_start: bool = False,
        init_cfg: dict | None = None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        self.identity_start = bool(identity_start)
        if num_history < 2 or num_future < 1 or min(num_history_layers, num_future_layers) < 1:
            raise ValueError(
                'PFTrackRefiner needs num_history >= 2, num_future >= 1 and >= 1 layer per transformer, '
                f'got {num_history}, {num_future}, {num_history_layers}, {num_future_layers}'
            )
        self.grid = GridSpec.coerce(grid)
        self.enabled = bool(enabled)
        self.embed_dims = embed_dims
        self.num_history = num_history
        self.num_future = num_future
        self.num_classes = num_classes
        self.time_temperature = time_temperature
        self.ref_eps = ref_eps
        if not self.enabled:
            return
        if pc_range is None:
            raise ValueError(
                "PFTrackRefiner needs pc_range, the released box code's range: set model.box_range (the "
                "detector hands it to the refiner) or the refiner's pc_range"
            )
        self.box_coder = ReleasedBoxCoder(pc_range)
        self.pc_range = self.box_coder.box_range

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

        branch = dict(embed_dims=embed_dims, num_hidden=num_reg_fcs, with_norm=True)
        self.reasoner = nn.ModuleDict(
            dict(
                history_temporal=stack(num_history_layers),
                history_spatial=stack(num_history_layers),
                future_temporal=stack(num_future_layers),
                cls_branch=LaGSQueryMLP(out_dims=num_classes, **branch),
                box_branch=LaGSQueryMLP(out_dims=RELEASED_CODE_SIZE, **branch),
                motion_branch=LaGSQueryMLP(out_dims=_MOTION_DIMS, **branch),
                time_mlp=nn.Sequential(
                    nn.Linear(embed_dims, embed_dims), nn.ReLU(), nn.Linear(embed_dims, embed_dims)
                ),
            )
        )

    def init_weights(self) -> None:
        super().init_weights()
        if self.enabled and self.init_cfg is None:  # as the released model: Xavier on matrices, zero biases
            for m in self.modules():
                if isinstance(m, nn.Linear):
                    nn.init.xavier_uniform_(m.weight)
                    nn.init.zeros_(m.bias)
        if self.enabled and self.identity_start:
            # The refiner starts as the identity on the decoder's outputs (see identity_start).
            for branch in ('cls_branch', 'box_branch', 'motion_branch'):
                nn.init.zeros_(self.reasoner[branch][-1].weight)
                nn.init.zeros_(self.reasoner[branch][-1].bias)

    # ------------------------------------------------------------------ tensors
    @staticmethod
    def _run(
        layers: nn.Module,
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
        stamps = time_stamp_encoding(num_steps, self.embed_dims, like, self.time_temperature)
        return self.reasoner['time_mlp'](stamps)

    def reason(
        self,
        query: Tensor,
        query_pos: Tensor,
        ref_points: Tensor,
        memory: Tensor,
        memory_pad: Tensor,
        cls_logits: Tensor | None = None,
        box_code: Tensor | None = None,
    ) -> STReasonerOutput:
        """History and future reasoning over one sample's N queries (the released block's forward).

        Args:
            query: (N, C) current queries (the decoder's output).
            query_pos: (N, C) their positional embedding (the decoder's query position).
            ref_points: (N, 3) their reference points, normalised over ``pc_range``.
            memory: (N, H, C) query history, oldest first, the current query in the last slot.
            memory_pad: (N, H) bool, True = empty slot. Only rows whose last slot is filled are
                refined; the cross-attention ignores empty slots, the self-attention sees all.
            cls_logits / box_code: (N, K) / (N, 10) values kept for rows that are not refined
                (zeros when omitted).

        Returns:
            :class:`STReasonerOutput`.
        """
        if not self.enabled:
            raise RuntimeError('PFTrackRefiner(enabled=False) has no reasoner to run')
        num, chans = query.shape
        hist, fut = self.num_history, self.num_future
        if (
            memory.shape != (num, hist, chans)
            or memory_pad.shape != (num, hist)
            or ref_points.shape != (num, 3)
        ):
            raise ValueError(
                f'PFTrackRefiner expects query (N, C), ref_points (N, 3), memory (N, {hist}, C) and '
                f'memory_pad (N, {hist}) with C = {self.embed_dims}; got {tuple(query.shape)}, '
                f'{tuple(ref_points.shape)}, {tuple(memory.shape)}, {tuple(memory_pad.shape)}'
            )
        if query_pos.shape != query.shape or chans != self.embed_dims:
            raise ValueError(
                f"query_pos, the decoder's query positional embedding, must match query "
                f'{tuple(query.shape)} (C = {self.embed_dims}), got {tuple(query_pos.shape)}'
            )
        parts = self.reasoner
        memory_pad = memory_pad.bool()
        cls_logits = query.new_zeros(num, self.num_classes) if cls_logits is None else cls_logits
        box_code = query.new_zeros(num, RELEASED_CODE_SIZE) if box_code is None else box_code

        # 1-2. history: per-query temporal attention, then all refined queries as one sequence.
        refined = ~memory_pad[:, -1]
        rows = refined.nonzero().squeeze(1)
        hist_pos = self.time_embedding(hist, query)  # (H, C)
        mem_v, pad_v = memory[rows], memory_pad[rows]
        hist_pos_v = hist_pos.expand(len(rows), hist, chans)
        temporal = self._run(
            parts['history_temporal'], query[rows, None], hist_pos_v[:, -1:], mem_v, hist_pos_v, pad_v
        )  # (V, 1, C)
        seq, seq_pos = temporal.transpose(0, 1), query_pos[rows][None]
        spatial = self._run(parts['history_spatial'], seq, seq_pos, seq, seq_pos, None)  # (1, V, C)
        new_query = spatial[0]
        query_out = query.index_copy(0, rows, new_query)
        memory_out = memory.clone()
        memory_out[rows, -1] = new_query.detach()

        # 3. refinement of class and box.
        logits_v = parts['cls_branch'](new_query)
        if self.identity_start:
            logits_v = logits_v + cls_logits[rows].to(logits_v.dtype)
        code_v, ref_v = self.box_coder.refine_centre(
            parts['box_branch'](new_query), ref_points[rows], self.ref_eps
        )
        cls_out = cls_logits.index_copy(0, rows, logits_v.to(cls_logits.dtype))

        # 4. future: zero queries on the later stamps of an (H + F)-stamp clock read every memory.
        clock = self.time_embedding(hist + fut, query)  # (H + F, C)
        fut_pos = clock[hist:].expand(num, fut, chans)
        mem_pos = clock[:hist].expand(num, hist, chans)
        future = self._run(
            parts['future_temporal'], torch.zeros_like(fut_pos), fut_pos, memory_out, mem_pos, memory_pad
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
            motion=parts['motion_branch'](future),
            refined=refined,
        )

    # ------------------------------------------------------------------ track instances
    def _check(self, inst: LaGSTrackInstances) -> None:
        sizes = (inst.embed_dims, inst.num_classes, inst.num_history, inst.num_future)
        ref = (self.embed_dims, self.num_classes, self.num_history, self.num_future)
        if sizes != ref:
            raise ValueError(
                f'PFTrackRefiner was built for (C, K, H, F) = {ref}, the track instances have {sizes}'
            )

    def forward(self, instances: LaGSTrackInstances, query_pos: Tensor) -> LaGSTrackInstances:
        """Refines one sample's queries (tracks and new detections alike).

        The history rolls first (PF-Track's frame shift: this frame's decoded outputs enter the newest
        slot), so every query has a newest slot and is refined.

        Args:
            instances: Q queries as decoded this frame, with their history of earlier frames.
            query_pos: (Q, C) the decoder's positional embedding of these queries
                (``TrackOccDecoder.query_pos(instances.ref_points)``); the cross-query attention uses it.

        Returns:
            the same queries with the history rolled (current frame in the last slot, holding the
            refined embedding and the decoded reference point, box, logits and score), refined
            ``query``, ``cls_logits``, ``scores``, ``boxes`` and ``ref_points`` (over the grid), and
            ``future_motion`` (Q, F, 3) metres per step, all steps valid. With ``enabled=False`` or no
            queries: ``instances`` itself.
        """
        if not self.enabled:
            return instances
        self._check(instances)
        num = len(instances)
        if num == 0:
            return instances
        query = instances.query
        if query_pos is None or query_pos.shape != query.shape:
            got = None if query_pos is None else tuple(query_pos.shape)
            raise ValueError(
                "PFTrackRefiner needs query_pos, the decoder's (Q, C) query positional embedding, of "
                f'shape {tuple(query.shape)}; got {got}'
            )
        memory = torch.cat([instances.hist_query[:, 1:], query[:, None]], 1)  # (Q, H, C)
        mem_valid = torch.cat([instances.hist_valid[:, 1:], instances.hist_valid.new_ones(num, 1)], 1)
        # Both ranges in the queries' dtype (float32-rounded 6.4 / 5.4 would offset float64 runs).
        grid_lo = self.grid.min_tensor(query.device, query.dtype)
        grid_size = self.grid.size_tensor(query.device, query.dtype)
        ref_pc = self.box_coder.normalise(grid_lo + instances.ref_points * grid_size)
        out = self.reason(
            query,
            query_pos.to(query),
            ref_pc,
            memory,
            ~mem_valid,
            cls_logits=instances.cls_logits if self.identity_start else None,
        )
        boxes = released_code_to_boxes(out.box_code)
        # frame_shift put the head's outputs in the newest history slot; the reasoner's memory holds
        # the refined embedding there.
        rolled = instances.push_history(instances)
        return rolled.replace(
            query=out.query,
            cls_logits=out.cls_logits,
            scores=out.scores,
            boxes=boxes,
            ref_points=(boxes[:, :3] - grid_lo) / grid_size,
            hist_query=out.memory,
            future_motion=out.motion,
            future_valid=torch.ones_like(instances.future_valid),
        )
