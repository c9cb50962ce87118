"""Inference merge of query predictions into a panoptic voxel labelling (stage 18).

Every query has a score s_q = its max class probability; queries with s_q < ``score_thr`` are
dropped, and so are semantic queries whose best class is a thing class or ``free`` (they only occur
when the semantic queries classify over every class, as in the released models: instances are the
instance queries' job, and free is "no mask fires"). A voxel x is then labelled by its *dominant*
query argmax_q s_q * m_q(x), provided that query's mask m_q(x) exceeds its threshold (``mask_thr``
for instance queries, ``stuff_mask_thr`` for semantic ones); every other voxel is ``free``. Two
modes decide among which queries the dominant one is sought (:data:`MERGE_MODES`):

* ``'override'`` (the paper's text, section "Inference"): the dominant query is found separately
  among the instance and among the semantic queries, and an instance voxel overrides a stuff voxel;
* ``'joint'`` (the released code, ``PanopticMaskPredictor`` + ``masks_to_volume``): one argmax over
  instance and semantic queries together, so a confident stuff query can win a voxel that a weak
  instance query would also claim. On ties the instance query wins (it comes first).

Free has no query of its own in either mode: it is "no mask fires".
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

#: The two merge rules, see the module docstring.
MERGE_MODES = ('override', 'joint')


def _dominant(scores: Tensor, masks: Tensor) -> tuple[Tensor, Tensor]:
    """Per voxel: index of argmax_q scores_q * masks_q and that query's mask (N,) each."""
    weighted = scores[:, None] * masks  # [Q, N]
    idx = weighted.argmax(0)
    return idx, masks.gather(0, idx[None]).squeeze(0)


def _check_inputs(
    inst_cls_probs: Tensor,
    inst_mask_probs: Tensor,
    sem_cls_probs: Tensor,
    sem_mask_probs: Tensor,
    thing_classes: Sequence[int],
    semantic_classes: Sequence[int],
    mode: str,
) -> None:
    if mode not in MERGE_MODES:
        raise ValueError(f'merge mode must be one of {MERGE_MODES}, got {mode!r}')
    if inst_cls_probs.shape[1] != len(thing_classes):
        raise ValueError(
            f'inst_cls_probs has {inst_cls_probs.shape[1]} classes but thing_classes has {len(thing_classes)}'
        )
    if sem_cls_probs.shape[1] != len(semantic_classes):
        raise ValueError(
            f'sem_cls_probs has {sem_cls_probs.shape[1]} classes but semantic_classes has '
            f'{len(semantic_classes)}'
        )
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


def _kept(cls_probs: Tensor, score_thr: float) -> tuple[Tensor, Tensor, Tensor]:
    """Scores (Q,), best class index (Q,) and the bool (Q,) of queries with score >= score_thr."""
    if cls_probs.shape[1] == 0:
        empty = cls_probs.new_zeros(cls_probs.shape[0])
        return empty, empty.long(), empty.bool()
    scores, labels = cls_probs.max(1)
    return scores, labels, scores >= score_thr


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
) -> tuple[Tensor, Tensor]:
    """Merges instance and semantic query predictions of one sample.

    Args:
        inst_cls_probs: (Q_i, K_t) class probabilities of the instance queries over ``thing_classes``.
        inst_mask_probs: (Q_i, X, Y, Z) mask probabilities m_q(x) (any spatial shape, equal for all).
        sem_cls_probs: (Q_s, K_s) class probabilities of the semantic queries over ``semantic_classes``.
        sem_mask_probs: (Q_s, X, Y, Z) mask probabilities.
        thing_classes: dataset class of each instance logit.
        semantic_classes: dataset class of each semantic logit (the stuff classes, or every class in
            the released models; semantic queries whose best class is a thing class or free are dropped).
        free_label: class of voxels where no mask fires.
        score_thr: queries with s_q < score_thr are dropped (paper and release: 0.2).
        mask_thr / stuff_mask_thr: the dominant instance / semantic query's mask must exceed these (0.5).
        inst_ids: (Q_i,) positive ids for the instance queries (track ids); default query index + 1.
        mode: ``'override'`` (paper text) or ``'joint'`` (released code), see the module docstring.

    Returns:
        pano_sem (X, Y, Z) long class per voxel; pano_inst (X, Y, Z) long, 0 = no instance.
    """
    _check_inputs(
        inst_cls_probs, inst_mask_probs, sem_cls_probs, sem_mask_probs, thing_classes, semantic_classes, mode
    )
    spatial = inst_mask_probs.shape[1:]
    device = inst_mask_probs.device
    if inst_ids is None:
        inst_ids = torch.arange(1, inst_cls_probs.shape[0] + 1, device=device)
    elif inst_ids.shape != (inst_cls_probs.shape[0],) or bool((inst_ids <= 0).any()):
        raise ValueError(f'inst_ids must be ({inst_cls_probs.shape[0]},) positive ids, got {inst_ids}')
    thing_lut = torch.as_tensor(list(thing_classes), dtype=torch.long, device=device)
    sem_lut = torch.as_tensor(list(semantic_classes), dtype=torch.long, device=device)
    not_stuff = torch.as_tensor([*thing_classes, free_label], dtype=torch.long, device=device)

    num_vox = spatial.numel()
    pano_sem = torch.full((num_vox,), free_label, dtype=torch.long, device=device)
    pano_inst = torch.zeros(num_vox, dtype=torch.long, device=device)

    sem_scores, sem_idx, sem_keep = _kept(sem_cls_probs, score_thr)
    sem_classes = sem_lut[sem_idx] if len(sem_lut) else sem_idx
    sem_keep = sem_keep & ~torch.isin(sem_classes, not_stuff)
    inst_scores, inst_idx, inst_keep = _kept(inst_cls_probs, score_thr)

    # Per kept query: score, dataset class, instance id (0 for semantic queries), mask threshold.
    inst_part = (
        inst_scores[inst_keep],
        thing_lut[inst_idx[inst_keep]] if len(thing_lut) else inst_idx[inst_keep],
        inst_ids[inst_keep].long(),
        inst_mask_probs[inst_keep].reshape(int(inst_keep.sum()), num_vox),
        mask_thr,
    )
    sem_part = (
        sem_scores[sem_keep],
        sem_classes[sem_keep],
        torch.zeros(int(sem_keep.sum()), dtype=torch.long, device=device),
        sem_mask_probs[sem_keep].reshape(int(sem_keep.sum()), num_vox),
        stuff_mask_thr,
    )
    if mode == 'joint':
        # One pool, instances first (they win ties); each query keeps its own mask threshold.
        scores, classes, ids, masks = (torch.cat([inst_part[i], sem_part[i]]) for i in range(4))
        thr = torch.cat(
            [
                scores.new_full((len(inst_part[0]),), mask_thr),
                scores.new_full((len(sem_part[0]),), stuff_mask_thr),
            ]
        )
        pools = [(scores, classes, ids, masks, thr)] if len(scores) else []
    else:
        # Semantic first, then the instances override where they fire.
        pools = [p for p in (sem_part, inst_part) if len(p[0])]
    for scores, classes, ids, masks, thr in pools:
        idx, mask = _dominant(scores, masks)
        thr_vox = thr[idx] if isinstance(thr, Tensor) else thr
        fired = mask > thr_vox
        pano_sem[fired] = classes[idx[fired]]
        pano_inst[fired] = ids[idx[fired]]
    return pano_sem.view(spatial), pano_inst.view(spatial)
