"""Matching and losses of the panoptic mask decoder (docs/decoder.md "Matching and losses").

Per decoder layer (deep supervision) and sample:

* instance (detection) queries are Hungarian-matched to GT instances (the paper's costs: focal
  class 2, box L1 0.25, mask BCE 1, dice 1); matched queries get class, box, mask BCE and dice
  losses (paper: 2, 0.25, 100 with positive weight 8, 5), unmatched ones the focal "no object"
  target;
* semantic queries are matched on the configured costs (paper text: mask BCE + dice; released
  code: focal class 2 + mask BCE 5 + dice 5), one GT mask per *semantic class* present in the
  visible region; losses: class, mask BCE, dice (paper: 2, 5, 5). The semantic classes are the stuff
  classes by default (paper text); the released models classify their semantic queries over every
  class, so there the thing classes (as one region per class, all its instances together) and
  ``free`` get semantic targets too (``semantic_classes``).

The loss and cost weights are configuration (``model.decoder.criterion`` in
``configs/_base_/models/lags_v99.py``), as in mmdet's Mask2Former configs.

Visible region: ``mask_camera`` and not ``ignore_label``; masks are neither matched nor supervised
outside it. Unless ``free`` is a semantic class, free voxels are negatives of every mask (free =
"no mask", see ``panoptic_merge``).

Where masks are evaluated (memory): the matching cost needs every query against every GT, so it is
computed on ``num_match_points`` visible voxels drawn uniformly at random per sample and layer
(Mask2Former's 12544): O(Q * P) instead of O(Q * 640k); ``None`` costs every visible voxel, as the
released code does. The losses of the *matched* queries are
computed exactly on all visible voxels: only M <= a few hundred queries, so O(M * N_visible) stays
bounded, and no sampling noise enters the gradient of small objects, which uniform point samples
would often miss (a car covers ~0.05% of the grid).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from mmdet.utils import reduce_mean
from mmdet3d.registry import MODELS, TASK_UTILS
from mmengine.model import BaseModule
from mmengine.structures import InstanceData
from torch import Tensor

from ...structures import NO_GT, PanopticClasses
from ..task_modules.box_coder_3d import BOX_CODE_SIZE, encode_boxes_3d
from ..utils.sample_meta import gravity_centre_boxes

#: Dense GT fields a data sample must carry (``LaGSLoadOccPanopticGT`` + ``LaGSPackOccInputs``).
GT_FIELDS = ('gt_pano_sem', 'gt_pano_inst', 'mask_camera')


@dataclass
class LaGSCriterionResult:
    """What the criterion returns.

    Attributes:
        losses: ``loss_*`` of the last decoder layer and ``d{i}.loss_*`` of the earlier ones.
        assigned_ids: per sample (Q_i,) int64 GT instance id the last layer matched to each instance
            query (``NO_GT`` = background); clip training carries it to the next frame.
    """

    losses: dict[str, Tensor]
    assigned_ids: list[Tensor]


@MODELS.register_module()
class LaGSPanopticCriterion(BaseModule):
    """Hungarian matching + losses of instance and semantic queries over all decoder layers.

    Args:
        thing_classes: dataset class of each instance-query logit, in logit order (any order; the
            paper nuScenes configs: the release's detection order (4, 10, 3, 9, 6, 2, 7, 5, 8, 1)).
        stuff_classes: the stuff classes (nuScenes: 0, 11..16).
        free_label: the free class (17); a mask target only where it is a semantic class.
        inst_cls_loss / inst_box_loss / inst_mask_loss / inst_dice_loss: mmdet loss configs of the
            matched instance queries (mask losses: sigmoid BCE with ``class_weight`` = positive weight,
            and dice).
        sem_cls_loss / sem_mask_loss / sem_dice_loss: the same for the semantic queries.
        inst_assigner / sem_assigner: ``LaGSHungarianAssigner3D`` configs with their match costs.
        ignore_label: voxels of this GT class are outside the supervised region.
        num_match_points: visible voxels sampled per sample for the matching costs (Mask2Former: 12544);
            ``None``: all visible voxels (released code).
        box_code_weights: per-value weights of the box L1 loss over the 10 box codes (PETR's: velocity
            0.2).
        semantic_classes: dataset class of each semantic-query logit; ``None`` means
            ``stuff_classes`` (paper text). Released: every class, ``free`` included (nuScenes
            ``range(18)``, Waymo ``range(16)``).
    """

    def __init__(
        self,
        thing_classes: Sequence[int],
        stuff_classes: Sequence[int],
        free_label: int,
        inst_cls_loss: dict,
        inst_box_loss: dict,
        inst_mask_loss: dict,
        inst_dice_loss: dict,
        sem_cls_loss: dict,
        sem_mask_loss: dict,
        sem_dice_loss: dict,
        inst_assigner: dict,
        sem_assigner: dict,
        ignore_label: int = 255,
        num_match_points: int | None = 12544,
        box_code_weights: Sequence[float] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2),
        semantic_classes: Sequence[int] | None = None,
        init_cfg: dict | None = None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        self.classes = PanopticClasses.of(thing_classes, stuff_classes, free_label, semantic_classes)
        if len(box_code_weights) != BOX_CODE_SIZE:
            raise ValueError(f'box_code_weights needs {BOX_CODE_SIZE} values, got {len(box_code_weights)}')
        if num_match_points is not None and num_match_points <= 0:
            raise ValueError(
                f'num_match_points must be positive or None (all voxels), got {num_match_points}'
            )
        self.thing_classes = self.classes.thing
        self.stuff_classes = self.classes.stuff
        self.semantic_classes = self.classes.semantic
        self.free_label = self.classes.free
        self.ignore_label = ignore_label
        self.num_match_points = num_match_points
        self.register_buffer('box_code_weights', torch.tensor(box_code_weights), persistent=False)

        self.inst_cls_loss = MODELS.build(inst_cls_loss)
        self.inst_box_loss = MODELS.build(inst_box_loss)
        self.inst_mask_loss = MODELS.build(inst_mask_loss)
        self.inst_dice_loss = MODELS.build(inst_dice_loss)
        self.sem_cls_loss = MODELS.build(sem_cls_loss)
        self.sem_mask_loss = MODELS.build(sem_mask_loss)
        self.sem_dice_loss = MODELS.build(sem_dice_loss)
        self.inst_assigner = TASK_UTILS.build(inst_assigner)
        self.sem_assigner = TASK_UTILS.build(sem_assigner)

    # ------------------------------------------------------------------ targets
    def prepare_targets(self, sample, grid_shape: Sequence[int], device: torch.device) -> dict:
        """Per-sample targets, shared by all decoder layers.

        Args:
            sample: a ``Det3DDataSample`` as ``LaGSPackOccInputs`` packs it, in the grid frame
                (``LaGSGridFrame``): data fields ``gt_pano_sem`` (X, Y, Z) long, ``gt_pano_inst``
                (X, Y, Z) long (0 = none), ``mask_camera`` (X, Y, Z) bool, and ``gt_instances_3d``
                with ``bboxes_3d`` (M boxes with velocity: mmdet3d boxes or an (M, 9) Tensor [x, y, z
                (gravity centre), l, w, h, yaw, vx, vy] metres / rad / m/s), ``labels_3d`` (M,)
                dataset classes (thing classes) and ``instance_ids`` (M,) ids as in ``gt_pano_inst``.
                Instances with voxels but no box are supervised without a box loss (class = their
                most frequent voxel class); boxes without voxels are fine.
            grid_shape: (X, Y, Z) of the decoder's volume.

        Returns:
            dict: ``vis_idx`` (N,) flat visible voxel indices; ``inst`` / ``sem`` InstanceData with
            ``labels`` (logit index), ``masks`` (M, N) bool over the visible voxels, and for ``inst``
            ``bboxes`` (M, 10) codes and ``bboxes_valid`` (M,) bool. ``sem`` holds one mask per
            semantic class with visible voxels, in logit order.
        """
        missing = [k for k in GT_FIELDS if k not in sample]
        if missing or 'gt_instances_3d' not in sample:
            raise KeyError(
                f'the data sample lacks the panoptic GT {missing or ["gt_instances_3d"]}: load it with '
                'LaGSLoadOccPanopticGT and pack it with LaGSPackOccInputs'
            )
        grid_shape = tuple(int(s) for s in grid_shape)
        for key in GT_FIELDS:
            if tuple(sample.get(key).shape) != grid_shape:
                raise ValueError(
                    f'{key} has shape {tuple(sample.get(key).shape)}, the decoder volume is {grid_shape}'
                )
        sem = sample.gt_pano_sem.to(device).long().flatten()
        inst = sample.gt_pano_inst.to(device).long().flatten()
        visible = sample.mask_camera.to(device).bool().flatten() & (sem != self.ignore_label)
        vis_idx = visible.nonzero().squeeze(1)
        sem_vis, inst_vis = sem[vis_idx], inst[vis_idx]

        gt_inst = sample.gt_instances_3d
        boxes = gravity_centre_boxes(gt_inst.bboxes_3d).to(device).float()
        box_labels = gt_inst.labels_3d.to(device).long()
        box_ids = gt_inst.instance_ids.to(device).long()
        if boxes.dim() != 2 or boxes.shape[1] != 9 or not (len(boxes) == len(box_labels) == len(box_ids)):
            raise ValueError(
                f'gt_bboxes_3d {tuple(boxes.shape)} must be (M, 9) with M = len(gt_labels_3d) '
                f'({len(box_labels)}) = len(gt_instance_ids) ({len(box_ids)})'
            )
        bad = ~self.classes.is_thing(box_labels)
        if bool(bad.any()):
            raise ValueError(
                f'gt_labels_3d holds classes {box_labels[bad].tolist()} outside thing_classes '
                f'{self.thing_classes}'
            )

        # Instances = boxes plus ids that occur only in the voxels (e.g. a box dropped by a range filter).
        voxel_ids = torch.unique(inst[inst != NO_GT])
        extra_ids = voxel_ids[~torch.isin(voxel_ids, box_ids)]
        extra_labels = []
        for iid in extra_ids.tolist():
            cls = int(torch.mode(sem[inst == iid]).values)
            if cls not in self.thing_classes:
                raise ValueError(
                    f'gt_pano_inst id {iid} has no box and its voxels are class {cls}, not a thing class'
                )
            extra_labels.append(cls)
        all_ids = torch.cat([box_ids, extra_ids])
        all_labels = self.classes.thing_index(torch.cat([box_labels, box_labels.new_tensor(extra_labels)]))
        codes = torch.cat([encode_boxes_3d(boxes), boxes.new_zeros(len(extra_ids), BOX_CODE_SIZE)])
        valid = torch.cat(
            [boxes.new_ones(len(boxes), dtype=torch.bool), boxes.new_zeros(len(extra_ids), dtype=torch.bool)]
        )
        inst_targets = InstanceData(
            labels=all_labels,
            masks=inst_vis[None, :] == all_ids[:, None],
            bboxes=codes,
            bboxes_valid=valid,
            instance_ids=all_ids,
        )

        semantic = torch.as_tensor(self.semantic_classes, device=device)
        class_masks = sem_vis[None, :] == semantic[:, None]  # [K_s, N]
        present = class_masks.any(1)
        sem_targets = InstanceData(
            labels=torch.arange(len(semantic), device=device)[present], masks=class_masks[present]
        )
        return dict(vis_idx=vis_idx, inst=inst_targets, sem=sem_targets)

    # ------------------------------------------------------------------ matching
    def _match(
        self, assigner, pred: InstanceData, gt: InstanceData, vis_feats: Tensor, mask_embed: Tensor
    ) -> Tensor:
        """(Q,) assigned GT index + 1 (0 = background), masks costed on sampled visible voxels."""
        num_vis = vis_feats.shape[1]
        with torch.no_grad():
            if num_vis > 0:
                if self.num_match_points is None:
                    sel = torch.arange(num_vis, device=vis_feats.device)
                else:
                    sel = torch.randperm(num_vis, device=vis_feats.device)[: self.num_match_points]
                pred.masks = (mask_embed.detach() @ vis_feats[:, sel].detach()).float()
                gt = InstanceData(**dict(gt.items()))
                gt.masks = gt.masks[:, sel]
            else:
                # Nothing visible: one constant dummy point gives every pair the same mask cost, which
                # leaves the assignment to the other costs.
                pred.masks = mask_embed.new_zeros(len(mask_embed), 1)
                gt = InstanceData(**dict(gt.items()))
                gt.masks = gt.masks.new_zeros(len(gt), 1)
            return assigner.assign(pred, gt).gt_inds

    # ------------------------------------------------------------------ losses
    def _mask_losses(
        self, mask_embed: Tensor, vis_feats: Tensor, targets: Tensor, bce, dice
    ) -> tuple[Tensor, Tensor]:
        """Summed (not averaged) BCE (mean over voxels per query) and dice over M matched queries."""
        if len(mask_embed) == 0 or vis_feats.shape[1] == 0:
            zero = mask_embed.sum() * 0.0 + vis_feats.sum() * 0.0
            return zero, zero
        logits = (mask_embed @ vis_feats).float()  # [M, N]
        target = targets.float()
        loss_bce = bce(logits, target, reduction_override='none').mean(1).sum()
        loss_dice = dice(logits, target, reduction_override='sum')
        return loss_bce, loss_dice

    def _match_instances(
        self,
        pred: InstanceData,
        gt: InstanceData,
        vis_feats: Tensor,
        mask_embed: Tensor,
        fixed: Tensor | None,
    ) -> Tensor:
        """(Q,) GT index + 1 per instance query; the first len(fixed) queries are tracks with fixed GT."""
        if fixed is None:
            return self._match(self.inst_assigner, pred, gt, vis_feats, mask_embed)
        n_t = len(fixed)
        if n_t > len(pred):
            raise ValueError(f'{n_t} track GT ids for only {len(pred)} instance queries')
        inds = torch.zeros(len(pred), dtype=torch.long, device=mask_embed.device)
        # A track keeps the GT instance with its id; a track whose id is gone (or NO_GT) is a negative.
        same = (fixed.to(gt.instance_ids.device)[:, None] == gt.instance_ids[None, :]) & (
            fixed[:, None] != NO_GT
        )
        has_gt = same.any(1)
        track_gt = same.float().argmax(1)
        inds[:n_t][has_gt] = track_gt[has_gt] + 1
        open_gt = torch.ones(len(gt), dtype=torch.bool, device=inds.device)
        open_gt[track_gt[has_gt]] = False
        # The remaining GT are matched among the new detection queries only.
        sub = self._match(self.inst_assigner, pred[n_t:], gt[open_gt], vis_feats, mask_embed[n_t:])
        open_idx = open_gt.nonzero().squeeze(1)
        inds[n_t:][sub > 0] = open_idx[sub[sub > 0] - 1] + 1
        return inds

    def loss_layer(
        self,
        layer: dict,
        vis_feats: list[Tensor],
        targets: list[dict],
        track_gt_ids: list[Tensor] | None = None,
    ) -> tuple[dict[str, Tensor], list[Tensor]]:
        """Losses of one decoder layer and, per sample, the (Q_i,) GT instance id matched to each
        instance query (``NO_GT`` = background); see :meth:`forward` for the inputs."""
        inst_logits, inst_embed, inst_boxes = (
            layer['inst_cls_logits'],
            layer['inst_mask_embed'],
            layer['inst_boxes'],
        )
        sem_logits, sem_embed = layer['sem_cls_logits'], layer['sem_mask_embed']
        num_things, num_semantic = inst_logits.shape[-1], sem_logits.shape[-1]
        if num_things != self.classes.num_thing or num_semantic != self.classes.num_semantic:
            raise ValueError(
                f'the decoder has {num_things} instance / {num_semantic} semantic logits, the criterion '
                f'{self.classes.num_thing} thing classes / {self.classes.num_semantic} semantic classes '
                f'{self.semantic_classes}'
            )
        inst_labels, sem_labels, assigned_ids = [], [], []
        n_inst = inst_logits.new_zeros(())
        n_sem = inst_logits.new_zeros(())
        n_box = inst_logits.new_zeros(())
        sums = {
            k: inst_logits.new_zeros(())
            for k in ('inst_box', 'inst_mask', 'inst_dice', 'sem_mask', 'sem_dice')
        }
        for b, tgt in enumerate(targets):
            feats = vis_feats[b]
            # instance queries
            gt_i = tgt['inst']
            pred_i = InstanceData(
                scores=inst_logits[b].detach().float(), bboxes=inst_boxes[b].detach().float()
            )
            fixed = None if track_gt_ids is None else track_gt_ids[b]
            inds = self._match_instances(pred_i, gt_i, feats, inst_embed[b], fixed)
            pos = (inds > 0).nonzero().squeeze(1)
            gt_of_pos = inds[pos] - 1
            labels = torch.full_like(inds, num_things)
            labels[pos] = gt_i.labels[gt_of_pos]
            inst_labels.append(labels)
            matched = torch.full_like(inds, NO_GT)
            matched[pos] = gt_i.instance_ids[gt_of_pos].to(inds)
            assigned_ids.append(matched)
            n_inst = n_inst + len(pos)
            box_ok = gt_i.bboxes_valid[gt_of_pos]
            pos_box, gt_box = pos[box_ok], gt_of_pos[box_ok]
            weights = self.box_code_weights.to(inst_boxes.dtype).expand(len(pos_box), -1)
            sums['inst_box'] = (
                sums['inst_box']
                + self.inst_box_loss(
                    inst_boxes[b, pos_box].float(), gt_i.bboxes[gt_box], weights, reduction_override='sum'
                )
                + inst_boxes[b].sum() * 0.0
            )
            n_box = n_box + len(pos_box)
            m_bce, m_dice = self._mask_losses(
                inst_embed[b, pos], feats, gt_i.masks[gt_of_pos], self.inst_mask_loss, self.inst_dice_loss
            )
            sums['inst_mask'] = sums['inst_mask'] + m_bce
            sums['inst_dice'] = sums['inst_dice'] + m_dice
            # semantic queries
            gt_s = tgt['sem']
            inds = self._match(
                self.sem_assigner, InstanceData(scores=sem_logits[b].detach()), gt_s, feats, sem_embed[b]
            )
            pos = (inds > 0).nonzero().squeeze(1)
            gt_of_pos = inds[pos] - 1
            labels = torch.full_like(inds, num_semantic)
            labels[pos] = gt_s.labels[gt_of_pos]
            sem_labels.append(labels)
            n_sem = n_sem + len(pos)
            s_bce, s_dice = self._mask_losses(
                sem_embed[b, pos], feats, gt_s.masks[gt_of_pos], self.sem_mask_loss, self.sem_dice_loss
            )
            sums['sem_mask'] = sums['sem_mask'] + s_bce
            sums['sem_dice'] = sums['sem_dice'] + s_dice

        # Averages over the matched queries of all ranks (mmdet's DETR convention), at least 1.
        n_inst, n_sem, n_box = (reduce_mean(n).clamp(min=1.0) for n in (n_inst, n_sem, n_box))
        losses = {
            'loss_inst_cls': self.inst_cls_loss(
                inst_logits.flatten(0, 1).float(), torch.cat(inst_labels), avg_factor=n_inst
            ),
            'loss_inst_box': sums['inst_box'] / n_box,
            'loss_inst_mask': sums['inst_mask'] / n_inst,
            'loss_inst_dice': sums['inst_dice'] / n_inst,
            'loss_sem_cls': self.sem_cls_loss(
                sem_logits.flatten(0, 1).float(), torch.cat(sem_labels), avg_factor=n_sem
            ),
            'loss_sem_mask': sums['sem_mask'] / n_sem,
            'loss_sem_dice': sums['sem_dice'] / n_sem,
        }
        return losses, assigned_ids

    def forward(
        self,
        layers: list[dict],
        volume: Tensor,
        batch_data_samples: Sequence,
        track_gt_ids: list[Tensor] | None = None,
    ) -> LaGSCriterionResult:
        """Losses of every decoder layer.

        Args:
            layers: per layer, the decoder's predictions: ``inst_cls_logits`` (B, Q_i, K_t),
                ``inst_mask_embed`` (B, Q_i, C), ``inst_boxes`` (B, Q_i, 10) codes, ``sem_cls_logits``
                (B, Q_s, K_s), ``sem_mask_embed`` (B, Q_s, C).
            volume: (B, C, X, Y, Z) voxel features V (mask logit = embedding . V(x)).
            batch_data_samples: B data samples with the GT, see :meth:`prepare_targets`.
            track_gt_ids: optional per sample (Q_t,) GT instance ids of the track queries that lead the
                instance queries: a track is assigned the GT with its id, or is a negative where that
                id is absent or ``NO_GT`` (tracking: a GT keeps its track; a track whose GT is gone is
                never re-matched); the other GT are Hungarian-matched among the remaining queries.

        Returns:
            the losses (``loss_*`` of the last layer, ``d{i}.loss_*`` of the earlier ones) and the last
            layer's assignment.
        """
        bsz = volume.shape[0]
        if len(batch_data_samples) != bsz:
            raise ValueError(f'got {len(batch_data_samples)} data samples for a batch of {bsz}')
        targets = [self.prepare_targets(s, volume.shape[2:], volume.device) for s in batch_data_samples]
        vis_feats = [volume[b].flatten(1)[:, t['vis_idx']] for b, t in enumerate(targets)]  # [C, N] each
        losses: dict[str, Tensor] = {}
        assigned_ids: list[Tensor] = []
        for i, layer in enumerate(layers):
            prefix = '' if i == len(layers) - 1 else f'd{i}.'
            layer_losses, assigned_ids = self.loss_layer(layer, vis_feats, targets, track_gt_ids)
            losses.update({prefix + k: v for k, v in layer_losses.items()})
        return LaGSCriterionResult(losses=losses, assigned_ids=assigned_ids)
