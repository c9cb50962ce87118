"""``LaGSPanopticFusionHead``: the inference merge of stage 18 as its own module.

Takes the decoder's last-layer predictions and the voxel features V, and, during tracking, the ids
and refined scores of the tracks the runtime tracker reports, and returns the panoptic labelling
(the way mmdet's Mask2Former keeps its ``panoptic_fusion_head`` apart from the mask head). The
per-voxel rule is :func:`merge_panoptic`; this module adds the score pre-filter and the chunking
over voxels that bound memory at the paper's grid size.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor

from ...structures import PanopticClasses
from ..task_modules.box_coder_3d import decode_boxes_3d
from .panoptic_merge import MERGE_MODES, merge_panoptic


@MODELS.register_module()
class LaGSPanopticFusionHead(BaseModule):
    """Merges instance and semantic query predictions into (class, instance id) per voxel.

    Args:
        thing_classes / stuff_classes / free_label: the decoder's classes (the detector fills them in
            from the decoder).
        semantic_classes: dataset class of each semantic logit (the decoder's ``classes.semantic``);
            ``None`` means ``stuff_classes`` (paper text); the released models use every class.
        score_thr: queries whose max class probability is below it are dropped (paper: 0.2).
        mask_thr / stuff_mask_thr: the dominant instance / stuff query's mask probability must exceed
            these for a voxel to take its label (paper: 0.5 / 0.5).
        merge_mode: ``'override'`` (paper text: instances override stuff) or ``'joint'`` (released
            code: one argmax over instance and semantic queries), see :mod:`.panoptic_merge`.
        chunk_voxels: voxels merged at a time; bounds memory at O(kept queries x chunk).
    """

    def __init__(
        self,
        thing_classes: Sequence[int],
        stuff_classes: Sequence[int],
        free_label: int,
        score_thr: float = 0.2,
        mask_thr: float = 0.5,
        stuff_mask_thr: float = 0.5,
        chunk_voxels: int = 65536,
        semantic_classes: Sequence[int] | None = None,
        merge_mode: str = 'override',
        init_cfg: dict | None = None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        self.classes = PanopticClasses.of(thing_classes, stuff_classes, free_label, semantic_classes)
        if merge_mode not in MERGE_MODES:
            raise ValueError(
                f'LaGSPanopticFusionHead: merge_mode must be one of {MERGE_MODES}, got {merge_mode!r}'
            )
        self.merge_mode = merge_mode
        for name, value in (
            ('score_thr', score_thr),
            ('mask_thr', mask_thr),
            ('stuff_mask_thr', stuff_mask_thr),
        ):
            if not 0.0 <= value <= 1.0:
                raise ValueError(
                    f'LaGSPanopticFusionHead: {name} must be a probability in [0, 1], got {value}'
                )
        if chunk_voxels < 1:
            raise ValueError(f'LaGSPanopticFusionHead: chunk_voxels must be positive, got {chunk_voxels}')
        self.score_thr, self.mask_thr, self.stuff_mask_thr = score_thr, mask_thr, stuff_mask_thr
        self.chunk_voxels = int(chunk_voxels)

    @staticmethod
    def tracked_scores(
        num_queries: int, num_classes: int, frame_index: Tensor, track_ids: Tensor, track_logits: Tensor
    ):
        """Per-query class probabilities and ids from the tracker's reported tracks.

        Only the reported tracks reach the merge, with their refined scores and track ids; every
        other query gets probability 0 (and id 0, never used since it cannot pass ``score_thr``).

        Args:
            num_queries / num_classes: Q and K_t of the decoder's instance logits.
            frame_index: (K,) int64 query rows of the reported tracks.
            track_ids: (K,) int64 positive track ids.
            track_logits: (K, K_t) refined class logits of the reported tracks.

        Returns:
            (Q, K_t) float probabilities and (Q,) int64 ids.
        """
        probs = track_logits.new_zeros(num_queries, num_classes).float()
        ids = torch.zeros(num_queries, dtype=torch.long, device=track_logits.device)
        probs[frame_index] = track_logits.float().sigmoid()
        ids[frame_index] = track_ids.long()
        return probs, ids

    @torch.no_grad()
    def forward(
        self,
        decoded: dict,
        volume: Tensor,
        inst_ids: list[Tensor] | None = None,
        inst_probs: list[Tensor] | None = None,
    ) -> list[dict]:
        """Panoptic voxel labels from the decoder's last layer.

        Args:
            decoded: the decoder's forward result (``layers[-1]`` is used).
            volume: (B, C, X, Y, Z) the V the decoder saw (mask logit = embedding . V(x)).
            inst_ids: optional per sample (Q,) positive ids of the detection queries (track ids);
                default query index + 1.
            inst_probs: optional per sample (Q, K_t) class probabilities replacing the decoder's
                (tracking: :meth:`tracked_scores`).

        Returns:
            per sample: ``pano_sem`` (X, Y, Z) long, ``pano_inst`` (X, Y, Z) long (0 = none), and for
            the detection queries that passed ``score_thr``: ``inst_query_idx`` (K,), ``inst_scores``
            (K,), ``inst_labels`` (K,) dataset classes, ``inst_boxes`` (K, 9) metric boxes.
        """
        last = decoded['layers'][-1]
        num_k = last['inst_cls_logits'].shape[-1]
        if num_k != self.classes.num_thing or last['sem_cls_logits'].shape[-1] != self.classes.num_semantic:
            raise ValueError(
                f'the decoder has {num_k} instance / {last["sem_cls_logits"].shape[-1]} semantic logits, the '
                f'fusion head {self.classes.num_thing} thing / {self.classes.num_semantic} semantic classes'
            )
        results = []
        for b in range(volume.shape[0]):
            if inst_probs is None:
                probs_b = last['inst_cls_logits'][b].float().sigmoid()
            else:
                probs_b = inst_probs[b].float()
                if probs_b.shape != last['inst_cls_logits'][b].shape:
                    raise ValueError(
                        f'inst_probs[{b}] has shape {tuple(probs_b.shape)}, the decoder has '
                        f'{tuple(last["inst_cls_logits"][b].shape)} instance logits'
                    )
            sem_probs = last['sem_cls_logits'][b].float().sigmoid()
            ids = (
                inst_ids[b]
                if inst_ids is not None
                else torch.arange(1, len(probs_b) + 1, device=volume.device)
            )
            # Masks only for queries that can survive the score threshold: 500 x 640k voxels would not fit.
            keep_i = (probs_b.max(1).values >= self.score_thr).nonzero().squeeze(1)
            keep_s = (sem_probs.max(1).values >= self.score_thr).nonzero().squeeze(1)
            # The merge is independent per voxel: run it on chunks of voxels so that memory stays
            # O(kept queries x chunk) (an untrained model can keep all 500 queries x 640k voxels).
            vol = volume[b].flatten(1)  # [C, X*Y*Z]
            inst_embed = last['inst_mask_embed'][b, keep_i]
            sem_embed = last['sem_mask_embed'][b, keep_s]
            pano_sem = torch.empty(vol.shape[1], dtype=torch.long, device=vol.device)
            pano_inst = torch.empty_like(pano_sem)
            for start in range(0, vol.shape[1], self.chunk_voxels):
                chunk = vol[:, start : start + self.chunk_voxels]
                sl = slice(start, start + chunk.shape[1])
                pano_sem[sl], pano_inst[sl] = merge_panoptic(
                    probs_b[keep_i],
                    (inst_embed @ chunk).float().sigmoid(),
                    sem_probs[keep_s],
                    (sem_embed @ chunk).float().sigmoid(),
                    self.classes.thing,
                    self.classes.semantic,
                    self.classes.free,
                    score_thr=self.score_thr,
                    mask_thr=self.mask_thr,
                    stuff_mask_thr=self.stuff_mask_thr,
                    inst_ids=ids[keep_i],
                    mode=self.merge_mode,
                )
            pano_sem, pano_inst = pano_sem.view(volume.shape[2:]), pano_inst.view(volume.shape[2:])
            scores, labels = probs_b[keep_i].max(1)
            results.append(
                dict(
                    pano_sem=pano_sem,
                    pano_inst=pano_inst,
                    inst_query_idx=keep_i,
                    inst_scores=scores,
                    inst_labels=self.classes.thing_label(labels),
                    inst_boxes=decode_boxes_3d(last['inst_boxes'][b, keep_i].float()),
                )
            )
        return results
