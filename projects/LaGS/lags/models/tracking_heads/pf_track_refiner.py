"""Spatio-temporal refinement of track queries in the manner of PF-Track (stage 16).

Written from the description of PF-Track (Pang et al., CVPR 2023) that LaGS adopts unchanged:

* **history (past) reasoning**: each query attends to its own memory of the last H frames'
  embeddings (cross-frame attention, one track at a time), then all queries of the frame attend to
  each other (cross-object attention), then an FFN; repeated ``num_history_layers`` times. The
  refined query predicts a refined class and box (the memory-bank supervision).
* **future reasoning**: the refined query again reads its memory and the other tracks and predicts
  its xy displacement for each of the next F frame steps. The tracker moves reference points by the
  first step and coasts an unrecorded track along the remaining ones.

Attention, FFN and MLP blocks are mmcv's / mmdet's; only their arrangement is specific.

``variant='released'`` swaps this compact design for the block of the authors' released stage-2
checkpoints (:class:`.PFTrackSTReasoner`, PF-Track's reasoner as LaGS configures it): it needs the
decoder's query positional embedding (``forward(instances, query_pos)``), replaces (rather than
adds to) the decoder's logits and box, and predicts a metric xyz motion per future step.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from mmcv.cnn.bricks.transformer import FFN, MultiheadAttention
from mmdet.models.layers import MLP
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor, nn

from ...structures import GridSpec, LaGSTrackInstances
from ..layers.positional_encodings import sine_encoding
from ..task_modules.box_coder_3d import BOX_CODE_SIZE, decode_boxes_3d, encode_boxes_3d
from ..task_modules.released_box_coder import RELEASED_CODE_SIZE, released_code_to_boxes
from .pf_track_st_reasoner import PFTrackSTReasoner

VARIANTS = ('compact', 'released')


class _TrackReasoningLayer(nn.Module):
    """Cross-frame attention (per track, over its memory) + cross-track attention + FFN.

    Each block is residual with post-LayerNorm, as in the decoder.
    """

    def __init__(self, embed_dims: int, num_heads: int, ffn_dims: int, dropout: float) -> None:
        super().__init__()
        self.frame_attn = MultiheadAttention(
            embed_dims, num_heads, attn_drop=dropout, proj_drop=dropout, batch_first=True
        )
        self.frame_norm = nn.LayerNorm(embed_dims)
        self.track_attn = MultiheadAttention(
            embed_dims, num_heads, attn_drop=dropout, proj_drop=dropout, batch_first=True
        )
        self.track_norm = nn.LayerNorm(embed_dims)
        self.ffn = FFN(embed_dims, ffn_dims, ffn_drop=dropout)
        self.ffn_norm = nn.LayerNorm(embed_dims)

    def forward(
        self, query: Tensor, query_pos: Tensor, memory: Tensor, memory_pos: Tensor, memory_pad: Tensor
    ) -> Tensor:
        """query, query_pos (Q, C); memory, memory_pos (Q, H, C); memory_pad (Q, H) True = empty slot."""
        # One attention batch per track: the track's query reads only its own past.
        x = self.frame_attn(
            query[:, None],
            memory,
            memory,
            query_pos=query_pos[:, None],
            key_pos=memory_pos,
            key_padding_mask=memory_pad,
        )[:, 0]
        x = self.frame_norm(x)
        # All tracks of the sample as one sequence (order-free: equivariant to permutations).
        x = self.track_norm(self.track_attn(x[None], query_pos=query_pos[None])[0])
        return self.ffn_norm(self.ffn(x))


@MODELS.register_module()
class PFTrackRefiner(BaseModule):
    """History and future reasoning over the track queries of one sample.

    Args:
        grid: the voxel grid (``GridSpec`` or its config dict); box centres are normalised over its
            range for the positional embedding.
        embed_dims: C of the queries (paper: 256).
        num_heads: attention heads.
        ffn_dims: hidden width of the FFNs.
        num_history: H frames in each track's memory, the current one included (paper: 3).
        num_future: F predicted frame steps (paper: 8).
        num_history_layers / num_future_layers: reasoning layers of each part (paper: 2 / 2).
        num_classes: K thing classes of the class head (nuScenes: 10).
        pos_num_feats: sine-encoding channels per axis of the positional embedding.
        num_reg_fcs: layers of the box and trajectory MLP heads.
        dropout: dropout of attentions and FFNs.
        enabled: False switches the refiner off (the paper's ablation): ``forward`` returns its input
            unchanged and no future is predicted, so tracks stay where they were last recorded.
        variant: ``'compact'`` (this design) or ``'released'`` (the released checkpoints' block,
            :class:`.PFTrackSTReasoner` under ``self.reasoner``; its layers follow ``num_heads``,
            ``ffn_dims``, ``num_history_layers`` / ``num_future_layers``, ``num_reg_fcs`` and
            ``dropout``; ``pos_num_feats`` is unused). Released values: ``ffn_dims=1024``, the
            other defaults (``num_heads=8``, 2 + 2 layers, ``num_reg_fcs=2``, ``dropout=0.1``).
        pc_range: ``'released'`` only (required there): [x0, y0, z0, x1, y1, z1] metres (grid frame),
            the box range over which the released block normalises reference points; the detector
            hands it ``model.box_range`` (the release's configs: [-51.2, -51.2, -1, 51.2, 51.2, 5.4]).
        time_temperature: ``'released'`` only: wavelength base of its time-stamp encoding.
    """

    def __init__(
        self,
        grid: GridSpec | Mapping,
        embed_dims: int = 256,
        num_heads: int = 8,
        ffn_dims: int = 512,
        num_history: int = 3,
        num_future: int = 8,
        num_history_layers: int = 2,
        num_future_layers: int = 2,
        num_classes: int = 10,
        pos_num_feats: int = 64,
        num_reg_fcs: int = 2,
        dropout: float = 0.1,
        enabled: bool = True,
        variant: str = 'compact',
        pc_range: Sequence[float] | None = None,
        time_temperature: float = 10000.0,
        init_cfg: dict | None = None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        if num_history < 1 or num_future < 1 or num_history_layers < 1 or num_future_layers < 1:
            raise ValueError(
                'PFTrackRefiner needs num_history, num_future, num_history_layers, num_future_layers >= 1, '
                f'got {num_history}, {num_future}, {num_history_layers}, {num_future_layers}'
            )
        if variant not in VARIANTS:
            raise ValueError(f'PFTrackRefiner variant must be one of {VARIANTS}, got {variant!r}')
        self.variant = variant
        self.enabled = bool(enabled)
        self.embed_dims = embed_dims
        self.num_history = num_history
        self.num_future = num_future
        self.num_classes = num_classes
        self.pos_num_feats = pos_num_feats
        self.grid = GridSpec.coerce(grid)
        if not self.enabled:
            return
        if variant == 'released':
            if pc_range is None:
                raise ValueError(
                    "PFTrackRefiner(variant='released') needs pc_range, the released box code's range: set "
                    "model.box_range (the detector hands it to the refiner) or the refiner's pc_range"
                )
            self.reasoner = PFTrackSTReasoner(
                embed_dims=embed_dims,
                num_heads=num_heads,
                ffn_dims=ffn_dims,
                num_history_layers=num_history_layers,
                num_future_layers=num_future_layers,
                num_history=num_history,
                num_future=num_future,
                num_classes=num_classes,
                code_size=RELEASED_CODE_SIZE,
                num_reg_fcs=num_reg_fcs,
                pc_range=pc_range,
                time_temperature=time_temperature,
                dropout=dropout,
            )
            return
        self.pos_mlp = MLP(3 * pos_num_feats, embed_dims, embed_dims, 2)
        self.time_embed = nn.Embedding(num_history, embed_dims)  # slot 0 oldest, H-1 current
        self.history_layers = nn.ModuleList(
            [
                _TrackReasoningLayer(embed_dims, num_heads, ffn_dims, dropout)
                for _ in range(num_history_layers)
            ]
        )
        self.future_layers = nn.ModuleList(
            [_TrackReasoningLayer(embed_dims, num_heads, ffn_dims, dropout) for _ in range(num_future_layers)]
        )
        self.cls_head = nn.Linear(embed_dims, num_classes)
        self.reg_head = MLP(embed_dims, embed_dims, BOX_CODE_SIZE, num_reg_fcs)
        self.traj_head = MLP(embed_dims, embed_dims, 2 * num_future, num_reg_fcs)

    def init_weights(self) -> None:
        super().init_weights()
        if self.enabled and self.variant == 'compact':
            # The class head refines the decoder's logits as a residual (as the box head refines its
            # box): zero at initialisation, so a fresh refiner keeps the decoder's scores, which the
            # tracker's birth / output thresholds act on from the first stage-2 iteration.
            nn.init.zeros_(self.cls_head.weight)
            nn.init.zeros_(self.cls_head.bias)

    def _check(self, inst: LaGSTrackInstances) -> None:
        sizes = (inst.embed_dims, inst.num_classes, inst.num_history, inst.num_future)
        ref = (self.embed_dims, self.num_classes, self.num_history, self.num_future)
        if sizes != ref:
            raise ValueError(
                f'PFTrackRefiner was built for (C, K, H, F) = {ref}, the track instances have {sizes}'
            )

    def _range(self, like: Tensor) -> tuple[Tensor, Tensor]:
        """Grid corner and extent (3,) metres: computed in float32, then cast to ``like``'s dtype."""
        lo = self.grid.min_tensor(like.device, torch.float32).to(like)
        return lo, self.grid.size_tensor(like.device, torch.float32).to(like)

    def _pos(self, centres: Tensor) -> Tensor:
        """(..., 3) metric centres -> (..., C) positional embedding."""
        lo, size = self._range(centres)
        points01 = (centres - lo) / size
        return self.pos_mlp(sine_encoding(points01, self.pos_num_feats).to(centres.dtype))

    def forward(self, instances: LaGSTrackInstances, query_pos: Tensor | None = None) -> LaGSTrackInstances:
        """Refines one sample's queries (tracks and new detections alike).

        Args:
            instances: Q queries as decoded this frame, with their history of earlier frames.
            query_pos: (Q, C) the decoder's positional embedding of these queries; required by
                ``variant='released'`` (its cross-track attention uses it), ignored by ``'compact'``.

        Returns:
            the same queries with the history rolled (current frame in the last slot, holding the
            refined embedding and the decoded reference point, box, logits and score), refined
            ``query``, ``cls_logits``, ``scores``, ``boxes`` and ``ref_points``, and ``future_motion``
            (Q, F, 3) metres per step (``'compact'``: z = 0), all steps valid. With ``enabled=False``:
            ``instances`` itself.
        """
        if not self.enabled:
            return instances
        self._check(instances)
        num = len(instances)
        if num == 0:
            return instances
        if self.variant == 'released':
            return self._forward_released(instances, query_pos)
        query, boxes = instances.query, instances.boxes
        memory = torch.cat([instances.hist_query[:, 1:], query[:, None]], 1)  # (Q, H, C)
        mem_boxes = torch.cat([instances.hist_boxes[:, 1:], boxes[:, None]], 1)  # (Q, H, 9)
        mem_valid = torch.cat([instances.hist_valid[:, 1:], instances.hist_valid.new_ones(num, 1)], 1)
        mem_pos = self._pos(mem_boxes[..., :3]) + self.time_embed.weight.to(query)[None]
        query_pos = mem_pos[:, -1]
        pad = ~mem_valid

        # History reasoning -> refined query, class and box.
        x = query
        for layer in self.history_layers:
            x = layer(x, query_pos, memory, mem_pos, pad)
        cls_logits = instances.cls_logits + self.cls_head(x)
        codes = encode_boxes_3d(boxes) + self.reg_head(x)
        refined_boxes = decode_boxes_3d(codes)

        # Future reasoning reads the memory as it will be kept: the refined embedding as the latest.
        memory = torch.cat([memory[:, :-1], x[:, None]], 1)
        f = x
        for layer in self.future_layers:
            f = layer(f, query_pos, memory, mem_pos, pad)
        future = self.traj_head(f).view(num, self.num_future, 2)

        lo, size = self._range(boxes)
        # The history keeps the decoder's outputs of this frame, the refined embedding as the newest
        # (as PF-Track's frame_shift + history reasoning); this design predicts no vertical motion.
        rolled = instances.push_history(instances)
        return rolled.replace(
            query=x,
            cls_logits=cls_logits,
            scores=cls_logits.sigmoid().amax(-1),
            boxes=refined_boxes,
            ref_points=(refined_boxes[:, :3] - lo) / size,
            hist_query=memory,
            future_motion=torch.cat([future, torch.zeros_like(future[..., :1])], -1),
            future_valid=torch.ones_like(instances.future_valid),
        )

    def _forward_released(
        self, instances: LaGSTrackInstances, query_pos: Tensor | None
    ) -> LaGSTrackInstances:
        """``variant='released'``: the history rolls (this frame's decoded query in the newest slot),
        the reasoner refines every query (all have a newest slot) and predicts F metric steps."""
        num = len(instances)
        if query_pos is None or query_pos.shape != instances.query.shape:
            got = None if query_pos is None else tuple(query_pos.shape)
            raise ValueError(
                "PFTrackRefiner(variant='released') needs query_pos, the decoder's (Q, C) query positional "
                f'embedding, of shape {tuple(instances.query.shape)}; got {got}'
            )
        query = instances.query
        memory = torch.cat([instances.hist_query[:, 1:], query[:, None]], 1)  # (Q, H, C)
        mem_valid = torch.cat([instances.hist_valid[:, 1:], instances.hist_valid.new_ones(num, 1)], 1)
        # Both ranges in the queries' dtype (float32-rounded 6.4 / 5.4 would offset float64 runs).
        grid_lo = self.grid.min_tensor(query.device, query.dtype)
        grid_size = self.grid.size_tensor(query.device, query.dtype)
        ref_pc = self.reasoner.box_coder.normalise(grid_lo + instances.ref_points * grid_size)
        out = self.reasoner(query, query_pos.to(query), ref_pc, memory, ~mem_valid)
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
