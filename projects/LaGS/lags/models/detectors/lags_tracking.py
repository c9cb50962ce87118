"""``LaGSTracking``: LaGS with tracking by attention (training stage 2, the paper's model)."""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import torch
from mmdet3d.registry import MODELS
from mmdet3d.structures import Det3DDataSample
from torch import Tensor

from ...structures import NO_GT
from ...structures.predictions import track_predictions
from ...structures.track_instances import LaGSTrackInstances
from ..encoders.encoder_output import EncoderOutput
from ..trackers.runtime_tracker import LaGSTrackFrame, instances_from_decoded
from ..utils import inject_shared
from ..utils.sample_meta import grid_pose, sequence_start, timestamp
from .common import LaGSFrameOutput, check_rank
from .lags import LaGS


@MODELS.register_module()
class LaGSTracking(LaGS):
    """LaGS whose decoder carries the previous frame's tracks as extra queries (stages 15-17).

    - Inference runs frame by frame (batch 1, scenes in order: ``LaGSSceneSequentialSampler``): the
      ``tracker`` (``LaGSRuntimeTracker``), reset by the data (``sequence_start``), propagates the
      tracks (predicted motion, ego compensation) into the decoder; the ``refiner``
      (``PFTrackRefiner``) refines every decoded query; the tracker records, births, ages and reports
      (the release's bookkeeping, slots in its order: detection queries first); the fusion head
      merges the reported slots with their ids; ``pred_track_instances`` are the reported tracks.
    - Training takes clips (``inputs['imgs']`` (B, T, N, 3, H, W), ``LaGSClipDataPreprocessor``):
      frame 0 is Hungarian-matched; matched queries become tracks that keep their GT for the rest of
      the clip (a track whose GT vanished is a negative); decoded queries are detached before the
      refiner, so memory does not grow with T, while a later frame's loss still reaches the refiner
      through the propagated track queries. Losses are averaged over samples and frames.

    Args:
        tracker: ``LaGSRuntimeTracker`` config (``grid`` from the model).
        refiner: ``PFTrackRefiner`` config (None or ``enabled=False``: no refinement); ``embed_dims``
            and ``num_classes`` (thing classes) come from the decoder, ``pc_range`` from ``box_range``.
        refiner_loss: ``PFTrackRefinerLoss`` config (thing classes from the decoder).
        frozen / **kwargs: as :class:`LaGS` (``frozen`` may name the refiner too).
    """

    def __init__(
        self,
        tracker: dict,
        refiner: dict | None = None,
        refiner_loss: dict | None = None,
        frozen: Sequence[str] = (),
        **kwargs,
    ) -> None:
        super().__init__(**kwargs)
        # Explicit per-sequence state, not an nn.Module (nothing to learn or save).
        self.tracker = MODELS.build(inject_shared(tracker, grid=self.grid))
        things = self.decoder.classes
        self.refiner = None
        if refiner is not None:
            boxes = {} if self.box_range is None else dict(pc_range=self.box_range)
            self.refiner = MODELS.build(
                inject_shared(
                    refiner,
                    grid=self.grid,
                    embed_dims=self.decoder.embed_dims,
                    num_classes=things.num_thing,
                    **boxes,
                )
            )
        self.refiner_loss = None
        if refiner_loss is not None:
            self.refiner_loss = MODELS.build(inject_shared(refiner_loss, thing_classes=things.thing))
        self.freeze(frozen)

    @property
    def _buffer_sizes(self) -> dict[str, int]:
        """History / future sizes of the track state: the refiner's, else the track defaults."""
        if self.refiner is None:
            return {}
        return dict(num_history=self.refiner.num_history, num_future=self.refiner.num_future)

    def _refine(self, frame: LaGSTrackInstances) -> LaGSTrackInstances:
        if self.refiner is None:
            return frame
        # The ST-Refiner attends across tracks with the decoder's query positions.
        return self.refiner(frame, self.decoder.query_pos(frame.ref_points))

    # ------------------------------------------------------------------ training
    def loss(self, batch_inputs_dict: dict, batch_data_samples: list, **kwargs) -> dict[str, Tensor]:
        """Stage-2 losses of B clips (``data_samples``: B lists of T samples)."""
        imgs = check_rank(batch_inputs_dict['imgs'], 6, type(self).__name__)
        bsz, num_frames = imgs.shape[:2]
        totals: dict[str, Tensor] = {}
        for b in range(bsz):
            for _, losses in self.iter_clip(imgs[b], batch_data_samples[b]):
                for key, value in losses.items():
                    totals[key] = totals.get(key, 0.0) + value / (bsz * num_frames)
        return totals

    def iter_clip(
        self, imgs: Tensor, clip: Sequence[Det3DDataSample]
    ) -> Iterator[tuple[LaGSFrameOutput, dict[str, Tensor]]]:
        """Clip training of one sample, frame by frame: yields (frame outputs, frame losses).

        Args:
            imgs: (T, N, 3, H, W) preprocessed images of the clip; clip: its T data samples in order.
        """
        if not isinstance(clip, (list, tuple)) or len(clip) != len(imgs):
            raise ValueError(f'a clip of {len(imgs)} frames needs a list of {len(imgs)} data samples')
        tracks: LaGSTrackInstances | None = None
        prev_pose = prev_time = None
        for t, sample in enumerate(clip):
            pose, time = grid_pose(sample), timestamp(sample)
            if tracks is not None:
                tracks = self.tracker.move(tracks, prev_pose, pose, time - prev_time)
            out = self.forward_frame(imgs[t : t + 1], [sample], tracks)
            fixed = None if tracks is None else [tracks.gt_ids]
            losses, assigned_ids = self.frame_losses(out, [sample], track_gt_ids=fixed)
            # Detached after decoding, before refinement: an earlier frame's decoder gets no
            # gradient from later frames, the refiner does (through the track queries).
            frame = instances_from_decoded(out.decoder, tracks, **self._buffer_sizes).detach()
            frame = frame.replace(gt_ids=assigned_ids[0].to(frame.device))
            refined = self._refine(frame)
            if self.refiner_loss is not None and refined is not frame:
                losses.update(self.refiner_loss(refined, clip, t))
            out.frame, out.refined = frame, refined
            yield out, losses
            # Tracks persist for the clip (a track whose GT vanished stays, as a negative);
            # detections matched to a GT are born.
            is_track = torch.arange(len(frame), device=frame.device) < out.decoder['num_track_queries']
            keep = is_track | (frame.gt_ids != NO_GT)
            tracks = refined[keep] if bool(keep.any()) else None
            prev_pose, prev_time = pose, time

    # ------------------------------------------------------------------ inference
    def predict_frame(self, imgs: Tensor, samples: list[Det3DDataSample]) -> tuple[list[dict], EncoderOutput]:
        """One frame of sequential tracking; ``tracks`` are the tracker's reported tracks (their ids
        painted into ``pano_inst``, dataset classes, scores, boxes)."""
        if len(samples) != 1:
            raise ValueError(
                f'tracking inference runs one frame at a time, got a batch of {len(samples)}: set '
                'test_dataloader.batch_size=1 (LaGSSceneSequentialSampler keeps scenes in order)'
            )
        sample, tracker = samples[0], self.tracker
        tracks = tracker.propagate(
            grid_pose(sample), timestamp(sample), sequence_start=sequence_start(sample)
        )
        out = self.forward_frame(imgs, samples, tracks)
        decoded = instances_from_decoded(out.decoder, tracks, **self._buffer_sizes)
        # The decoder puts the track queries first; the release's slots are the detection queries
        # first, then the tracks (slot -> decoder row).
        num, num_tracks = len(decoded), out.decoder['num_track_queries']
        rows = torch.cat([torch.arange(num_tracks, num), torch.arange(num_tracks)]).to(decoded.device)
        head = decoded[rows]
        refined = self._refine(head)
        slots = tracker.slots(head[: num - num_tracks], tracks)
        reported = tracker.update(LaGSTrackFrame(slots, head, None if refined is head else refined))
        inst, fusion = reported.instances, self.panoptic_fusion_head
        probs, ids = fusion.tracked_scores(
            num, decoded.num_classes, rows[reported.frame_index], inst.ids, inst.cls_logits
        )
        result = fusion(out.decoder, out.encoder.voxel_feats, inst_ids=[ids], inst_probs=[probs])[0]
        labels = (
            fusion.classes.thing_label(inst.cls_logits.argmax(-1)) if len(inst) else inst.ids.new_zeros(0)
        )
        result['tracks'] = track_predictions(inst.ids, inst.scores, labels, inst.boxes)
        return [result], out.encoder
