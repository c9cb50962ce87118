"""``LaGSPanopticFusionHead``: the inference merge of stage 18 as its own module.

Takes the decoder's last-layer predictions and the voxel features V, and, during tracking, the ids
and refined class logits of the tracks the runtime tracker reports, and returns the panoptic
labelling (the way mmdet's Mask2Former keeps its ``panoptic_fusion_head`` apart from the mask head).
The rule is :mod:`.panoptic_merge` (the release's ``PanopticMaskPredictor`` with
``merge_mode='joint'``); this module computes the mask logits (embedding . V(x)) only for the queries
that pass the filters, in chunks of voxels, which bounds memory at the paper's grid size.

Class order: instance logit k is the dataset class ``thing_classes[k]`` everywhere (decoder,
criterion, refiner, this merge). The released nuScenes models order their instance logits as the
detection classes of the release (car, truck, bus, trailer, motorcycle, bicycle, pedestrian,
construction_vehicle, traffic_cone, barrier), so the paper configs set ``thing_classes=(4, 10, 3, 9,
6, 2, 7, 5, 8, 1)`` (Occ3D ids) and converted checkpoints need no permutation.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor

from ...structures import PanopticClasses
from ..task_modules.box_coder_3d import decode_boxes_3d
from .panoptic_merge import MERGE_MODES, VoxelMerger, at_least_float32, select_queries


@MODELS.register_module()
class LaGSPanopticFusionHead(BaseModule):
    """Merges instance and semantic query predictions into (class, instance id) per voxel.

    Args:
        thing_classes / stuff_classes / free_label: the decoder's classes (the detector fills them in
            from the decoder); instance logit k is ``thing_classes[k]``.
        semantic_classes: dataset class of each semantic logit (the decoder's ``classes.semantic``);
            ``None`` means ``stuff_classes`` (paper text); the released models use every class.
        score_thr: instance queries need a max class probability above it (strict; release 0.2).
        mask_thr / stuff_mask_thr: the dominant instance / semantic query's own mask probability must
            exceed these for a voxel to take its label (strict; release 0.5 / 0.5).
        chunk_voxels: voxels merged at a time; bounds memory at O(kept queries x chunk).
        merge_mode: ``'override'`` (paper text: instances override stuff) or ``'joint'`` (released
            code: one argmax over instance and semantic queries), see :mod:`.panoptic_merge`.
        sem_score_thr: semantic queries need a max class probability above it (None: ``score_thr``;
            release 0.2).
        overlap_thr: queries whose painted / occupied voxel ratio is not above it are dropped
            (release 0.0: only queries that paint nothing; a positive value is the Mask2Former-style
            filter of the release's semantic-only predictor, off in every config).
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
        sem_score_thr: float | None = None,
        overlap_thr: float = 0.0,
        init_cfg: dict | None = None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        self.classes = PanopticClasses.of(thing_classes, stuff_classes, free_label, semantic_classes)
        if merge_mode not in MERGE_MODES:
            raise ValueError(
                f'LaGSPanopticFusionHead: merge_mode must be one of {MERGE_MODES}, got {merge_mode!r}'
            )
        self.merge_mode = merge_mode
        sem_score_thr = score_thr if sem_score_thr is None else sem_score_thr
        for name, value in (
            ('score_thr', score_thr),
            ('sem_score_thr', sem_score_thr),
            ('mask_thr', mask_thr),
            ('stuff_mask_thr', stuff_mask_thr),
            ('overlap_thr', overlap_thr),
        ):
            if not 0.0 <= value <= 1.0:
                raise ValueError(
                    f'LaGSPanopticFusionHead: {name} must be a probability in [0, 1], got {value}'
                )
        if chunk_voxels < 1:
            raise ValueError(f'LaGSPanopticFusionHead: chunk_voxels must be positive, got {chunk_voxels}')
        self.score_thr, self.sem_score_thr = float(score_thr), float(sem_score_thr)
        self.mask_thr, self.stuff_mask_thr = float(mask_thr), float(stuff_mask_thr)
        self.overlap_thr = float(overlap_thr)
        self.chunk_voxels = int(chunk_voxels)

    @staticmethod
    def tracked_scores(
        num_queries: int, num_classes: int, frame_index: Tensor, track_ids: Tensor, track_logits: Tensor
    ):
        """Per-query class probabilities and ids from the tracker's reported tracks.

        Only the reported tracks reach the merge (the release's ``instance_valid``), with their
        refined class logits and track ids; every other query gets probability 0 (and id 0, never
        used: it cannot pass ``score_thr``).

        Args:
            num_queries / num_classes: Q and K_t of the decoder's instance logits.
            frame_index: (K,) int64 query rows of the reported tracks.
            track_ids: (K,) int64 positive track ids.
            track_logits: (K, K_t) refined class logits of the reported tracks.

        Returns:
            (Q, K_t) float probabilities and (Q,) int64 ids.
        """
        logits = at_least_float32(track_logits)
        probs = logits.new_zeros(num_queries, num_classes)
        ids = torch.zeros(num_queries, dtype=torch.long, device=track_logits.device)
        probs[frame_index] = logits.sigmoid()
        ids[frame_index] = track_ids.long()
        return probs, ids

    def _merge(
        self,
        inst_probs: Tensor,
        sem_probs: Tensor,
        inst_ids: Tensor | None,
        inst_valid: Tensor | None,
        num_vox: int,
        masks: Callable[[Tensor, Tensor, int, int], tuple[Tensor, Tensor]],
    ) -> tuple[Tensor, Tensor, VoxelMerger]:
        """Runs the merge over ``num_vox`` voxels; ``masks(inst_index, sem_index, start, stop)`` gives
        the (K_i, n) / (K_s, n) mask probabilities of the kept queries on voxels start:stop."""
        sel = select_queries(
            inst_probs,
            sem_probs,
            self.classes.thing,
            self.classes.semantic,
            self.classes.free,
            self.score_thr,
            self.sem_score_thr,
            inst_valid,
        )
        merger = VoxelMerger(
            sel,
            self.classes.free,
            inst_ids=inst_ids,
            mode=self.merge_mode,
            mask_thr=self.mask_thr,
            stuff_mask_thr=self.stuff_mask_thr,
            overlap_thr=self.overlap_thr,
            num_vox=num_vox,
        )
        inst_index, sem_index = sel.inst_index, sel.sem_index
        # The merge is independent per voxel except for the overlap counts, which the merger sums.
        for start in range(0, num_vox, self.chunk_voxels):
            stop = min(start + self.chunk_voxels, num_vox)
            merger.add(start, *masks(inst_index, sem_index, start, stop))
        pano_sem, pano_inst = merger.result()
        return pano_sem, pano_inst, merger

    @torch.no_grad()
    def merge_logits(
        self,
        inst_cls_logits: Tensor,
        inst_mask_logits: Tensor,
        sem_cls_logits: Tensor,
        sem_mask_logits: Tensor,
        inst_ids: Tensor | None = None,
        inst_valid: Tensor | None = None,
        return_details: bool = False,
    ) -> dict:
        """The merge of one sample from its logits (the release's ``process_single``).

        Args:
            inst_cls_logits: (Q_i, K_t) instance class logits.
            inst_mask_logits: (Q_i, *S) instance mask logits over any spatial shape S.
            sem_cls_logits: (Q_s, K_s) semantic class logits.
            sem_mask_logits: (Q_s, *S) semantic mask logits.
            inst_ids: (Q_i,) positive instance ids (track ids); default query index + 1.
            inst_valid: optional (Q_i,) bool, False drops the query (tracking: not reported).
            return_details: add the merge bookkeeping (``merge_mode='joint'``; see
                :func:`.panoptic_merge.merge_panoptic`) under ``details``.

        Returns:
            ``pano_sem`` (*S) int64, ``pano_inst`` (*S) int64 (0 = none), and ``details`` if asked.
        """
        self._check_counts(inst_cls_logits.shape[-1], sem_cls_logits.shape[-1])
        spatial = inst_mask_logits.shape[1:]
        if sem_mask_logits.shape[1:] != spatial or len(inst_mask_logits) != len(inst_cls_logits):
            raise ValueError(
                f'mask logits {tuple(inst_mask_logits.shape)} / {tuple(sem_mask_logits.shape)} do not fit '
                f'the class logits {tuple(inst_cls_logits.shape)} / {tuple(sem_cls_logits.shape)}'
            )
        inst_flat, sem_flat = inst_mask_logits.flatten(1), sem_mask_logits.flatten(1)

        def masks(ii: Tensor, si: Tensor, start: int, stop: int) -> tuple[Tensor, Tensor]:
            return (
                at_least_float32(inst_flat[ii, start:stop]).sigmoid(),
                at_least_float32(sem_flat[si, start:stop]).sigmoid(),
            )

        pano_sem, pano_inst, merger = self._merge(
            at_least_float32(inst_cls_logits).sigmoid(),
            at_least_float32(sem_cls_logits).sigmoid(),
            inst_ids,
            inst_valid,
            spatial.numel(),
            masks,
        )
        out = dict(pano_sem=pano_sem.view(spatial), pano_inst=pano_inst.view(spatial))
        if return_details:
            details = merger.details()
            details['dominant_index'] = details['dominant_index'].view(spatial)
            out['details'] = details
        return out

    def _check_counts(self, num_inst_logits: int, num_sem_logits: int) -> None:
        if num_inst_logits != self.classes.num_thing or num_sem_logits != self.classes.num_semantic:
            raise ValueError(
                f'the decoder has {num_inst_logits} instance / {num_sem_logits} semantic logits, the '
                f'fusion head {self.classes.num_thing} thing / {self.classes.num_semantic} semantic classes'
            )

    @torch.no_grad()
    def forward(
        self,
        decoded: dict,
        volume: Tensor,
        inst_ids: list[Tensor] | None = None,
        inst_probs: list[Tensor] | None = None,
        inst_valid: list[Tensor] | None = None,
    ) -> list[dict]:
        """Panoptic voxel labels from the decoder's last layer.

        Args:
            decoded: the decoder's forward result (``layers[-1]`` is used).
            volume: (B, C, X, Y, Z) the V the decoder saw (mask logit = embedding . V(x)).
            inst_ids: optional per sample (Q,) positive ids of the instance queries (track ids);
                default query index + 1.
            inst_probs: optional per sample (Q, K_t) class probabilities replacing the decoder's
                (tracking: :meth:`tracked_scores`).
            inst_valid: optional per sample (Q,) bool; False drops the query (the release's
                ``instance_valid``; tracking: the track is not reported).

        Returns:
            per sample: ``pano_sem`` (X, Y, Z) long, ``pano_inst`` (X, Y, Z) long (0 = none), and for
            the instance queries kept by the merge's filters: ``inst_query_idx`` (K,),
            ``inst_scores`` (K,), ``inst_labels`` (K,) dataset classes, ``inst_boxes`` (K, 9) metric.
        """
        last = decoded['layers'][-1]
        self._check_counts(last['inst_cls_logits'].shape[-1], last['sem_cls_logits'].shape[-1])
        results = []
        for b in range(volume.shape[0]):
            if inst_probs is None:
                probs_b = at_least_float32(last['inst_cls_logits'][b]).sigmoid()
            else:
                probs_b = at_least_float32(inst_probs[b])
                if probs_b.shape != last['inst_cls_logits'][b].shape:
                    raise ValueError(
                        f'inst_probs[{b}] has shape {tuple(probs_b.shape)}, the decoder has '
                        f'{tuple(last["inst_cls_logits"][b].shape)} instance logits'
                    )
            sem_probs = at_least_float32(last['sem_cls_logits'][b]).sigmoid()
            vol = volume[b].flatten(1)  # [C, X*Y*Z]
            inst_embed, sem_embed = last['inst_mask_embed'][b], last['sem_mask_embed'][b]

            # Masks only for the kept queries: 500 queries x 640k voxels would not fit.
            def masks(
                ii: Tensor, si: Tensor, start: int, stop: int, vol=vol, inst=inst_embed, sem=sem_embed
            ) -> tuple[Tensor, Tensor]:
                chunk = vol[:, start:stop]
                return at_least_float32(inst[ii] @ chunk).sigmoid(), at_least_float32(
                    sem[si] @ chunk
                ).sigmoid()

            pano_sem, pano_inst, merger = self._merge(
                probs_b,
                sem_probs,
                None if inst_ids is None else inst_ids[b],
                None if inst_valid is None else inst_valid[b],
                vol.shape[1],
                masks,
            )
            sel = merger.selection
            keep_i = sel.inst_index
            results.append(
                dict(
                    pano_sem=pano_sem.view(volume.shape[2:]),
                    pano_inst=pano_inst.view(volume.shape[2:]),
                    inst_query_idx=keep_i,
                    inst_scores=sel.inst_scores[keep_i],
                    inst_labels=sel.inst_labels[keep_i],
                    inst_boxes=decode_boxes_3d(last['inst_boxes'][b, keep_i].float()),
                )
            )
        return results
