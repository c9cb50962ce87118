"""Supervision of the spatio-temporal refiner (stage 16), as PF-Track supervises it.

* memory-bank loss: the refined class (sigmoid focal; paper weight 2) and box (L1 on the box codes;
  0.25) of every query, with the same targets as the decoder's last layer;
* trajectory loss: L1 (0.5) between the predicted and the ground-truth per-step xy motion.

The weights are configuration (``lags_refiner_loss`` in ``configs/_base_/models/lags_tracking.py``).
The losses are mmdet's; this module builds the targets of a clip frame from the GT instance ids the
decoder's matching assigned to its queries, and normalises like the decoder criterion (by the number
of positives over all ranks, at least 1).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from mmdet.utils import reduce_mean
from mmdet3d.registry import MODELS
from torch import Tensor, nn

from ...structures import NO_GT, LaGSTrackInstances, relative_pose, thing_logit_index, transform_points
from ..task_modules.box_coder_3d import BOX_CODE_SIZE, encode_boxes_3d
from ..utils.sample_meta import grid_boxes, grid_pose

TRAJ_NORMALIZERS = ('valid_steps', 'all_values')


@MODELS.register_module()
class PFTrackRefinerLoss(nn.Module):
    """Memory-bank and trajectory losses of :class:`~lags.models.tracking_heads.PFTrackRefiner`.

    Args:
        thing_classes: dataset class of each refined class logit (the detector fills in the
            decoder's).
        cls_loss / box_loss / traj_loss: mmdet loss configs (paper: FocalLoss weight 2.0,
            L1Loss weight 0.25, L1Loss weight 0.5).
        box_code_weights: per-value weights of the box L1 over the 10 codes (velocity 0.2, as the
            decoder criterion).
        traj_normalizer: what the summed trajectory L1 is divided by: ``'valid_steps'`` (default: the
            supervised (query, step) pairs over all ranks) or ``'all_values'`` (every predicted value,
            Q x F x 2, unsupervised ones counting as zero error; the released LaGS training).
    """

    def __init__(
        self,
        thing_classes: Sequence[int],
        cls_loss: dict,
        box_loss: dict,
        traj_loss: dict,
        box_code_weights: Sequence[float] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2),
        traj_normalizer: str = 'valid_steps',
    ) -> None:
        super().__init__()
        if traj_normalizer not in TRAJ_NORMALIZERS:
            raise ValueError(f'traj_normalizer must be one of {TRAJ_NORMALIZERS}, got {traj_normalizer!r}')
        self.traj_normalizer = traj_normalizer
        if len(box_code_weights) != BOX_CODE_SIZE:
            raise ValueError(f'box_code_weights needs {BOX_CODE_SIZE} values, got {len(box_code_weights)}')
        self.thing_classes = tuple(int(c) for c in thing_classes)
        self.cls_loss = MODELS.build(cls_loss)
        self.box_loss = MODELS.build(box_loss)
        self.traj_loss = MODELS.build(traj_loss)
        self.register_buffer('box_code_weights', torch.tensor(box_code_weights), persistent=False)

    def targets(
        self, frame: LaGSTrackInstances, clip: Sequence, t: int
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Labels, boxes and trajectory targets of frame ``t``'s queries from their GT instance ids.

        Args:
            frame: the frame's queries; ``frame.gt_ids`` (Q,) is the GT instance id each was
                assigned (``NO_GT``: background).
            clip: the clip's data samples in time order (GT boxes in the grid frame, ``grid2global``).
            t: index of the frame in ``clip``.

        Returns:
            ``labels`` (Q,) int64 thing-logit index (K = background), ``gt_boxes`` (Q, 9) metric boxes,
            ``gt_future`` (Q, F, 2) per-step xy motion and ``gt_future_valid`` (Q, F) bool. The
            trajectory target of step k is the GT centre displacement from frame t+k to t+k+1 of the
            same instance, expressed in frame t (only where both frames are in the clip).
        """
        device = frame.device
        num_things = len(self.thing_classes)
        num_q = len(frame)
        labels = torch.full((num_q,), num_things, dtype=torch.long, device=device)
        gt_boxes = torch.zeros(num_q, 9, device=device)
        gt_future = torch.zeros(num_q, frame.num_future, 2, device=device)
        gt_future_valid = torch.zeros(num_q, frame.num_future, dtype=torch.bool, device=device)
        pose_t = grid_pose(clip[t])
        centres = []  # per future frame: {instance id: centre (3,) in frame t}
        for k in range(t, len(clip)):
            inst = clip[k].gt_instances_3d
            if len(inst.instance_ids) == 0:
                centres.append({})
                continue
            pts = grid_boxes(clip[k])[:, :3].to(torch.float64)
            pts = transform_points(pts, relative_pose(grid_pose(clip[k]), pose_t))
            centres.append({int(i): p for i, p in zip(inst.instance_ids.tolist(), pts)})
        inst_t = clip[t].gt_instances_3d
        row_of_id = {int(i): r for r, i in enumerate(inst_t.instance_ids.tolist())}
        boxes_t = grid_boxes(clip[t]).to(device)
        row_labels = thing_logit_index(inst_t.labels_3d, self.thing_classes)
        for q, gid in enumerate(frame.gt_ids.tolist()):
            if gid == NO_GT or gid not in row_of_id:
                continue
            row = row_of_id[gid]
            labels[q] = row_labels[row]
            gt_boxes[q] = boxes_t[row].float()
            for step in range(min(frame.num_future, len(centres) - 1)):
                a, b = centres[step].get(gid), centres[step + 1].get(gid)
                if a is not None and b is not None:
                    gt_future[q, step] = (b - a)[:2].float().to(device)
                    gt_future_valid[q, step] = True
        return labels, gt_boxes, gt_future, gt_future_valid

    def forward(self, refined: LaGSTrackInstances, clip: Sequence, t: int) -> dict[str, Tensor]:
        """Losses of frame ``t``'s refined queries (``refined.gt_ids``: their GT ids), see
        :meth:`targets` and :meth:`loss_by_targets`."""
        labels, gt_boxes, gt_future, gt_valid = self.targets(refined, clip, t)
        # The trajectory loss is on the horizontal motion (future_motion is xyz).
        motion_xy = refined.future_motion[..., :2]
        return self.loss_by_targets(
            refined.cls_logits, refined.boxes, motion_xy, labels, gt_boxes, gt_future, gt_valid
        )

    def loss_by_targets(
        self,
        cls_logits: Tensor,
        boxes: Tensor,
        future_motion: Tensor,
        labels: Tensor,
        gt_boxes: Tensor,
        gt_future: Tensor,
        gt_future_valid: Tensor,
    ) -> dict[str, Tensor]:
        """Losses of one frame's refined queries (all samples' queries concatenated).

        Args:
            cls_logits: (Q, K) refined class logits.
            boxes: (Q, 9) refined metric boxes [x, y, z, l, w, h, yaw, vx, vy].
            future_motion: (Q, F, 2) predicted per-step xy motion, metres.
            labels: (Q,) int64 class of each query's target, K = background (no target).
            gt_boxes: (Q, 9) metric target boxes; rows of background queries are ignored.
            gt_future: (Q, F, 2) ground-truth per-step xy motion (metres, current frame).
            gt_future_valid: (Q, F) bool, steps that exist in the ground truth (ignored for background).

        Returns:
            ``loss_refine_cls``, ``loss_refine_box``, ``loss_traj``.
        """
        num, num_classes = cls_logits.shape
        if boxes.shape != (num, 9) or gt_boxes.shape != (num, 9):
            raise ValueError(
                f'boxes and gt_boxes must be ({num}, 9), got {tuple(boxes.shape)} and {tuple(gt_boxes.shape)}'
            )
        if labels.shape != (num,) or labels.dtype != torch.int64:
            raise ValueError(f'labels must be int64 ({num},), got {labels.dtype} {tuple(labels.shape)}')
        if (labels < 0).any() or (labels > num_classes).any():
            raise ValueError(f'labels must be in [0, {num_classes}] ({num_classes} = background)')
        if future_motion.shape != gt_future.shape or future_motion.shape[:1] != (num,):
            raise ValueError(
                f'future_motion {tuple(future_motion.shape)} and gt_future {tuple(gt_future.shape)} must '
                f'both be ({num}, F, 2)'
            )
        if gt_future_valid.shape != future_motion.shape[:2] or gt_future_valid.dtype != torch.bool:
            raise ValueError(
                f'gt_future_valid must be bool {tuple(future_motion.shape[:2])}, got '
                f'{gt_future_valid.dtype} {tuple(gt_future_valid.shape)}'
            )
        pos = labels < num_classes
        n_pos = reduce_mean(pos.sum().to(cls_logits.dtype)).clamp(min=1.0)
        loss_cls = self.cls_loss(cls_logits, labels, avg_factor=n_pos)

        pos_idx = pos.nonzero().squeeze(1)
        weights = self.box_code_weights.to(boxes.dtype).expand(len(pos_idx), -1)
        loss_box = (
            self.box_loss(
                encode_boxes_3d(boxes[pos_idx]),
                encode_boxes_3d(gt_boxes[pos_idx].to(boxes.dtype)),
                weights,
                reduction_override='sum',
            )
            / n_pos
            + boxes.sum() * 0.0  # keeps every query in the graph when there are no positives
        )

        step_ok = gt_future_valid & pos[:, None]  # (Q, F)
        if self.traj_normalizer == 'valid_steps':
            n_steps = reduce_mean(step_ok.sum().to(future_motion.dtype)).clamp(min=1.0)
        else:
            n_steps = future_motion.new_tensor(float(max(future_motion.numel(), 1)))
        step_w = step_ok[..., None].to(future_motion.dtype).expand_as(future_motion)
        loss_traj = (
            self.traj_loss(future_motion, gt_future.to(future_motion.dtype), step_w, reduction_override='sum')
            / n_steps
            + future_motion.sum() * 0.0
        )
        return dict(loss_refine_cls=loss_cls, loss_refine_box=loss_box, loss_traj=loss_traj)
