"""Inference merge of query predictions into a panoptic voxel labelling (stage 18).

The released rule (``PanopticMaskPredictor.process_single`` + ``masks_to_volume`` of the authors'
code, ``merge_mode='joint'`` in the paper configs):

1. **Query score and class.** Per query, the sigmoid of every class logit, then max / argmax over
   the classes (``torch.max``: ties go to the lowest logit index). Instance logit k is the dataset
   class ``thing_classes[k]`` (the released nuScenes order is the *detection* order, so
   ``thing_classes`` is not sorted), semantic logit k the class ``semantic_classes[k]``.
2. **Filters.** An instance query is kept iff it is valid (``inst_valid``; tracking: the tracker
   reports it) and its score > ``score_thr`` (strict). A semantic query is kept iff its score
   > ``sem_score_thr`` (strict) and its class is neither a thing class nor ``free``: instances are
   the instance queries' job, free is "no mask fires" ('others', class 0 on Occ3D, is stuff).
3. **Dominance.** The kept queries are concatenated, instances first, each in slot order. Per voxel
   x the dominant query is argmax_q s_q * m_q(x) (first index on exact ties, so an instance query
   beats a semantic one). The voxel takes the dominant query's class and id only if *that query's
   own* mask m_q(x) exceeds its threshold (``mask_thr`` for instance queries, ``stuff_mask_thr``
   for semantic ones; strict); otherwise it is ``free`` without an instance, even where another
   query's mask exceeds its threshold.
4. **Overlap filter.** A query whose painted voxels (dominant and over threshold) make up a share
   of its occupied voxels (mask over threshold) not above ``overlap_thr`` is dropped and its voxels
   stay free. The release uses 0.0, which drops only queries that paint nothing (a no-op on the
   output); a positive value is the Mask2Former-style filter of the release's semantic-only
   predictor (0.7 there), kept as an option.

``mode='override'`` is the paper's text instead: the dominant query is sought separately among the
instance and among the semantic queries, and an instance voxel overrides a stuff voxel.

Instance ids: ``inst_ids`` per instance query (tracking: track ids), default query index + 1; a voxel
without an instance holds ``no_instance_id`` (this package: 0, its ids are positive; the release
uses -1 with ids from 0, which is ours minus one: see :mod:`lags.evaluation.functional.prediction_io`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

#: The two merge rules, see the module docstring.
MERGE_MODES = ('override', 'joint')
#: "No instance" in this package's panoptic outputs (its instance ids are positive).
NO_INSTANCE = 0


def at_least_float32(x: Tensor) -> Tensor:
    """``x`` in float32 if it is a narrower float (half / bfloat16), else unchanged (float64 stays)."""
    return x.to(torch.promote_types(x.dtype, torch.float32))


def query_scores(cls_probs: Tensor) -> tuple[Tensor, Tensor]:
    """Score (max probability) and logit index (argmax, lowest index on ties) per query.

    Args:
        cls_probs: (Q, K) class probabilities (sigmoid of the logits); K = 0 gives scores 0.

    Returns:
        (Q,) float scores and (Q,) int64 logit indices.
    """
    if cls_probs.shape[1] == 0:
        zeros = cls_probs.new_zeros(cls_probs.shape[0])
        return zeros, zeros.long()
    return cls_probs.max(1)


@dataclass(frozen=True)
class QuerySelection:
    """Which queries take part in the merge, with their scores and dataset classes.

    Attributes:
        inst_scores / inst_labels / inst_keep: (Q_i,) score, dataset class and "kept" of every
            instance query (``inst_labels`` = ``thing_classes[argmax]``).
        sem_scores / sem_labels / sem_keep: (Q_s,) the same for the semantic queries.
    """

    inst_scores: Tensor
    inst_labels: Tensor
    inst_keep: Tensor
    sem_scores: Tensor
    sem_labels: Tensor
    sem_keep: Tensor

    @property
    def inst_index(self) -> Tensor:
        """(K_i,) slot indices of the kept instance queries, in slot order."""
        return self.inst_keep.nonzero().squeeze(1)

    @property
    def sem_index(self) -> Tensor:
        """(K_s,) slot indices of the kept semantic queries, in slot order."""
        return self.sem_keep.nonzero().squeeze(1)


def select_queries(
    inst_cls_probs: Tensor,
    sem_cls_probs: Tensor,
    thing_classes: Sequence[int],
    semantic_classes: Sequence[int],
    free_label: int,
    score_thr: float,
    sem_score_thr: float,
    inst_valid: Tensor | None = None,
) -> QuerySelection:
    """Steps 1 and 2 of the module docstring: scores, dataset classes and filters of every query.

    Args:
        inst_cls_probs: (Q_i, K_t) instance class probabilities; logit k is ``thing_classes[k]``.
        sem_cls_probs: (Q_s, K_s) semantic class probabilities; logit k is ``semantic_classes[k]``.
        thing_classes / semantic_classes / free_label: dataset classes.
        score_thr / sem_score_thr: instance / semantic queries need a score above these (strict).
        inst_valid: optional (Q_i,) bool, False drops the query (tracking: not reported).
    """
    if inst_cls_probs.shape[1] != len(thing_classes):
        raise ValueError(
            f'inst_cls_probs has {inst_cls_probs.shape[1]} classes but thing_classes has {len(thing_classes)}'
        )
    if sem_cls_probs.shape[1] != len(semantic_classes):
        raise ValueError(
            f'sem_cls_probs has {sem_cls_probs.shape[1]} classes but semantic_classes has '
            f'{len(semantic_classes)}'
        )
    device = inst_cls_probs.device
    thing_lut = torch.as_tensor(list(thing_classes), dtype=torch.long, device=device)
    sem_lut = torch.as_tensor(list(semantic_classes), dtype=torch.long, device=device)
    not_stuff = torch.as_tensor([*thing_classes, free_label], dtype=torch.long, device=device)

    inst_scores, inst_idx = query_scores(inst_cls_probs)
    inst_labels = thing_lut[inst_idx] if len(thing_lut) else inst_idx
    inst_keep = inst_scores > score_thr
    if inst_valid is not None:
        if inst_valid.shape != inst_keep.shape or inst_valid.dtype != torch.bool:
            raise ValueError(
                f'inst_valid must be a ({inst_keep.shape[0]},) bool tensor, got {tuple(inst_valid.shape)} '
                f'{inst_valid.dtype}'
            )
        inst_keep = inst_keep & inst_valid.to(device)
    sem_scores, sem_idx = query_scores(sem_cls_probs)
    sem_labels = sem_lut[sem_idx] if len(sem_lut) else sem_idx
    sem_keep = (sem_scores > sem_score_thr) & ~torch.isin(sem_labels, not_stuff)
    return QuerySelection(inst_scores, inst_labels, inst_keep, sem_scores, sem_labels, sem_keep)


class _Pool:
    """One argmax pool: per voxel the dominant query and whether its own mask fires."""

    def __init__(self, scores: Tensor, thr: Tensor, num_vox: int) -> None:
        self.scores, self.thr = scores, thr
        device = scores.device
        self.dominant = torch.zeros(num_vox, dtype=torch.long, device=device)
        self.fired = torch.zeros(num_vox, dtype=torch.bool, device=device)
        self.occupied = torch.zeros(len(scores), dtype=torch.long, device=device)

    def add(self, start: int, masks: Tensor) -> None:
        """Merges the voxels ``start : start + masks.shape[1]``; masks (K, n) probabilities."""
        if not len(self.scores):
            return
        stop = start + masks.shape[1]
        idx = (self.scores.to(masks.dtype)[:, None] * masks).argmax(0)  # torch: first index on ties
        occ = masks > self.thr.to(masks.dtype)[:, None]
        self.dominant[start:stop] = idx
        self.fired[start:stop] = occ.gather(0, idx[None]).squeeze(0)
        self.occupied += occ.sum(1)

    def painted(self) -> Tensor:
        """(K,) voxels each query paints (dominant and its mask over threshold)."""
        return torch.bincount(self.dominant[self.fired], minlength=len(self.scores))

    def overlap(self) -> Tensor:
        """(K,) float32 painted / occupied (0 where nothing is occupied), as the release divides."""
        occ = self.occupied.to(torch.float32)
        return torch.where(self.occupied > 0, self.painted().to(torch.float32) / occ.clamp_min(1), 0.0)


def _masks_of(masks: Tensor, index: Tensor, num_vox: int) -> Tensor:
    return masks[index].reshape(len(index), num_vox)


def merge_panoptic(
    inst_cls_probs: Tensor,
    inst_mask_probs: Tensor,
    sem_cls_probs: Tensor,
    sem_mask_probs: Tensor,
    thing_classes: Sequence[int],
    semantic_classes: Sequence[int],
    free_label: int,
    score_thr: float = 0.2,
    mask_thr: float = 0.5,
    stuff_mask_thr: float = 0.5,
    inst_ids: Tensor | None = None,
    mode: str = 'override',
    *,
    sem_score_thr: float | None = None,
    inst_valid: Tensor | None = None,
    overlap_thr: float = 0.0,
    no_instance_id: int = NO_INSTANCE,
    return_details: bool = False,
) -> tuple[Tensor, Tensor] | tuple[Tensor, Tensor, dict]:
    """Merges instance and semantic query predictions of one sample (see the module docstring).

    Args:
        inst_cls_probs: (Q_i, K_t) class probabilities of the instance queries over ``thing_classes``.
        inst_mask_probs: (Q_i, *S) mask probabilities m_q(x) over any spatial shape S (ours
            [X, Y, Z]; the release's [Z, Y, X] works alike).
        sem_cls_probs: (Q_s, K_s) class probabilities of the semantic queries over ``semantic_classes``.
        sem_mask_probs: (Q_s, *S) mask probabilities.
        thing_classes: dataset class of each instance logit, in logit order (any order).
        semantic_classes: dataset class of each semantic logit (the stuff classes, or every class in
            the released models).
        free_label: class of voxels where no dominant mask fires.
        score_thr: instance queries need a score above it (release and paper: 0.2).
        mask_thr / stuff_mask_thr: the dominant instance / semantic query's mask must exceed these (0.5).
        inst_ids: (Q_i,) ids of the instance queries (track ids); default query index + 1. Every kept
            query's id must be above ``no_instance_id``.
        mode: ``'override'`` (paper text) or ``'joint'`` (released code).
        sem_score_thr: semantic queries need a score above it (None: ``score_thr``; release 0.2).
        inst_valid: optional (Q_i,) bool, False drops the query (tracking: tracks not reported).
        overlap_thr: queries with painted / occupied <= overlap_thr are dropped (release 0.0).
        no_instance_id: id of voxels without an instance (ours 0, the release's -1).
        return_details: also return the joint merge's bookkeeping (``mode='joint'`` only).

    Returns:
        pano_sem (*S) int64 class per voxel; pano_inst (*S) int64 instance id, ``no_instance_id`` = none;
        with ``return_details`` a dict over the K kept queries in merge order: ``source_query`` (K,)
        (instance slot q, or Q_i + s for semantic slot s), ``n_painted`` (K,), ``overlap`` (K,)
        float32, ``included`` (K,) bool, ``dominant_index`` (*S) index into the K, plus the
        :class:`QuerySelection` as ``selection``.
    """
    _check_inputs(inst_cls_probs, inst_mask_probs, sem_cls_probs, sem_mask_probs, mode)
    sel = select_queries(
        inst_cls_probs,
        sem_cls_probs,
        thing_classes,
        semantic_classes,
        free_label,
        score_thr,
        score_thr if sem_score_thr is None else sem_score_thr,
        inst_valid,
    )
    spatial = inst_mask_probs.shape[1:]
    merger = VoxelMerger(
        sel,
        free_label,
        inst_ids=inst_ids,
        mode=mode,
        mask_thr=mask_thr,
        stuff_mask_thr=stuff_mask_thr,
        overlap_thr=overlap_thr,
        num_vox=spatial.numel(),
        no_instance_id=no_instance_id,
    )
    num_vox = spatial.numel()
    merger.add(
        0,
        _masks_of(inst_mask_probs, sel.inst_index, num_vox),
        _masks_of(sem_mask_probs, sel.sem_index, num_vox),
    )
    pano_sem, pano_inst = (t.view(spatial) for t in merger.result())
    if not return_details:
        return pano_sem, pano_inst
    details = merger.details()
    details['dominant_index'] = details['dominant_index'].view(spatial)
    return pano_sem, pano_inst, details


def _check_inputs(
    inst_cls_probs: Tensor, inst_mask_probs: Tensor, sem_cls_probs: Tensor, sem_mask_probs: Tensor, mode: str
) -> None:
    if mode not in MERGE_MODES:
        raise ValueError(f'merge mode must be one of {MERGE_MODES}, got {mode!r}')
    if (
        inst_mask_probs.shape[0] != inst_cls_probs.shape[0]
        or sem_mask_probs.shape[0] != sem_cls_probs.shape[0]
    ):
        raise ValueError(
            f'mask and class predictions disagree on the number of queries: inst {inst_mask_probs.shape[0]} '
            f'vs {inst_cls_probs.shape[0]}, sem {sem_mask_probs.shape[0]} vs {sem_cls_probs.shape[0]}'
        )
    if sem_mask_probs.shape[1:] != inst_mask_probs.shape[1:]:
        raise ValueError(
            f'instance masks {tuple(inst_mask_probs.shape[1:])} and semantic masks '
            f'{tuple(sem_mask_probs.shape[1:])} differ'
        )


class VoxelMerger:
    """Steps 3 and 4 of the module docstring over voxels fed in chunks (the fusion head's memory bound).

    Feed every voxel once with :meth:`add` (the masks of the kept queries only, in
    :class:`QuerySelection` order), then read :meth:`result`. Per voxel it keeps the dominant query
    of each pool (8 bytes) so that the overlap filter, which needs whole-grid counts, can run at the end.

    Args:
        selection: the kept queries (:func:`select_queries`).
        free_label: class of voxels without a painting query.
        inst_ids: (Q_i,) ids of all instance queries; default slot index + 1.
        mode / mask_thr / stuff_mask_thr / overlap_thr / no_instance_id: see :func:`merge_panoptic`.
        num_vox: voxels of the grid.
    """

    def __init__(
        self,
        selection: QuerySelection,
        free_label: int,
        *,
        inst_ids: Tensor | None,
        mode: str,
        mask_thr: float,
        stuff_mask_thr: float,
        overlap_thr: float,
        num_vox: int,
        no_instance_id: int = NO_INSTANCE,
    ) -> None:
        if mode not in MERGE_MODES:
            raise ValueError(f'merge mode must be one of {MERGE_MODES}, got {mode!r}')
        sel = self.selection = selection
        device = sel.inst_scores.device
        num_inst = len(sel.inst_scores)
        if inst_ids is None:
            inst_ids = torch.arange(num_inst, device=device) + no_instance_id + 1
        elif inst_ids.shape != (num_inst,):
            raise ValueError(f'inst_ids must be ({num_inst},) ids, got shape {tuple(inst_ids.shape)}')
        inst_index, sem_index = sel.inst_index, sel.sem_index
        kept_ids = inst_ids.to(device).long()[inst_index]
        if bool((kept_ids <= no_instance_id).any()):
            raise ValueError(
                f'inst_ids of kept queries must be above the no-instance id {no_instance_id}, got '
                f"{kept_ids[kept_ids <= no_instance_id].tolist()[:10]} (our ids are the release's + 1, "
                'see lags.evaluation.functional.prediction_io.from_official_ids)'
            )
        self.mode, self.free_label, self.no_instance_id = mode, int(free_label), int(no_instance_id)
        self.overlap_thr, self.num_vox, self.num_inst = float(overlap_thr), int(num_vox), num_inst
        scores = torch.cat([sel.inst_scores[inst_index], sel.sem_scores[sem_index]])
        self.classes = torch.cat([sel.inst_labels[inst_index], sel.sem_labels[sem_index]])
        self.ids = torch.cat(
            [kept_ids, torch.full((len(sem_index),), self.no_instance_id, dtype=torch.long, device=device)]
        )
        self.source = torch.cat([inst_index, sem_index + num_inst])
        thr = torch.cat(
            [
                scores.new_full((len(inst_index),), mask_thr),
                scores.new_full((len(sem_index),), stuff_mask_thr),
            ]
        )
        k_i = len(inst_index)
        if mode == 'joint':
            self.pools = [(slice(0, len(scores)), _Pool(scores, thr, self.num_vox))]
        else:  # semantic first, the instances paint over them
            self.pools = [
                (slice(k_i, len(scores)), _Pool(scores[k_i:], thr[k_i:], self.num_vox)),
                (slice(0, k_i), _Pool(scores[:k_i], thr[:k_i], self.num_vox)),
            ]
        self._next = 0

    def add(self, start: int, inst_masks: Tensor, sem_masks: Tensor) -> None:
        """Voxels ``start : start + n``: (K_i, n) and (K_s, n) mask probabilities of the kept queries."""
        if start != self._next:
            raise ValueError(f'voxels must be added in order: expected start {self._next}, got {start}')
        masks = torch.cat([inst_masks, sem_masks.to(inst_masks.dtype)])
        for rows, pool in self.pools:
            pool.add(start, masks[rows])
        self._next = start + masks.shape[1]

    def result(self) -> tuple[Tensor, Tensor]:
        """(N,) int64 classes and (N,) int64 instance ids of every voxel."""
        if self._next != self.num_vox:
            raise ValueError(f'{self._next} of {self.num_vox} voxels were merged')
        device = self.classes.device
        pano_sem = torch.full((self.num_vox,), self.free_label, dtype=torch.long, device=device)
        pano_inst = torch.full((self.num_vox,), self.no_instance_id, dtype=torch.long, device=device)
        for rows, pool in self.pools:
            if not len(pool.scores):
                continue
            included = pool.overlap() > self.overlap_thr
            paint = pool.fired & included[pool.dominant]
            winner = pool.dominant[paint]
            pano_sem[paint] = self.classes[rows][winner]
            pano_inst[paint] = self.ids[rows][winner]
        return pano_sem, pano_inst

    def details(self) -> dict:
        """The joint merge's bookkeeping (see :func:`merge_panoptic`'s ``return_details``)."""
        if self.mode != 'joint':
            raise ValueError("merge details exist for mode='joint' only (one argmax pool)")
        (_, pool) = self.pools[0]
        overlap = pool.overlap()
        return dict(
            selection=self.selection,
            source_query=self.source,
            n_painted=pool.painted(),
            overlap=overlap,
            included=overlap > self.overlap_thr,
            dominant_index=pool.dominant,
        )
