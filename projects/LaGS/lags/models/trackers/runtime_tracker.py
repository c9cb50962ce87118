"""Runtime tracker: track birth, survival, outputs and query propagation (stages 15 and 17).

Tracking by attention needs no association step: the decoder receives the previous frame's track
queries in front of its learned detection queries, so row i of the decoded set is track i. What is
left is bookkeeping, done here on an explicit :class:`LaGSTrackInstances` state:

* ``propagate`` (start of a frame) moves the tracks of the previous frame into the current one: by
  their predicted future step (refiner) or by velocity * dt, then ego-motion compensated;
* ``update`` (end of a frame, after decoding and refinement) keeps a track while it had a score
  above ``track_score_thr`` within the last ``max_missed_frames`` frames, starts tracks from new
  detections above ``birth_score_thr``, and reports the tracks above ``output_score_thr``.

A sequence starts when the data says so (``sequence_start`` of the frame's metadata, or ``reset()``),
never from timestamps or hidden attributes. One tracker serves one sample of the batch.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple

import torch
from mmdet3d.registry import MODELS
from torch import Tensor

from ...structures import GridSpec
from .ego_motion import relative_pose, rotate_xy, transform_boxes, transform_points
from .track_instances import UNBORN_ID, LaGSTrackInstances


class LaGSTrackerOutput(NamedTuple):
    """What :meth:`LaGSRuntimeTracker.update` reports for one frame.

    Attributes:
        instances: the reported tracks (score > ``output_score_thr``), ids >= ``first_id``.
        frame_index: (K,) int64 rows of the ``frame`` passed to ``update`` they come from (to pick
            their masks from the decoder output).
    """

    instances: LaGSTrackInstances
    frame_index: Tensor


@MODELS.register_module()
class LaGSRuntimeTracker:
    """Track life cycle and propagation for one sample (see the module docstring for the protocol).

    Args:
        grid: the voxel grid (``GridSpec`` or its config dict); reference points are normalised over
            its range.
        birth_score_thr: a new detection starts a track when its score exceeds this (paper: 0.4).
        track_score_thr: a track counts as seen in a frame when its score exceeds this (paper: 0.4).
        max_missed_frames: a track survives up to this many consecutive unseen frames (paper: 7).
        output_score_thr: tracks reported in a frame need a score above this (paper: 0.2).
        per_frame: the Per-Frame baseline: nothing is propagated and every frame's detections get
            fresh ids (never reused within a sequence).
        fill_missed_with_prediction: an unseen track keeps the position it was propagated to (the
            predicted trajectory) and its remaining predicted steps, instead of the low-confidence
            decoded box (PF-Track's occlusion handling).
        use_future_motion: move tracks by the refiner's predicted step where one exists; otherwise
            (or when False) by velocity * dt.
        first_id: the first id of a sequence (0 is "no instance" in panoptic outputs).
    """

    def __init__(
        self,
        grid: GridSpec | Mapping,
        birth_score_thr: float = 0.4,
        track_score_thr: float = 0.4,
        max_missed_frames: int = 7,
        output_score_thr: float = 0.2,
        per_frame: bool = False,
        fill_missed_with_prediction: bool = True,
        use_future_motion: bool = True,
        first_id: int = 1,
    ) -> None:
        for name, thr in (
            ('birth_score_thr', birth_score_thr),
            ('track_score_thr', track_score_thr),
            ('output_score_thr', output_score_thr),
        ):
            if not 0.0 <= thr <= 1.0:
                raise ValueError(f'LaGSRuntimeTracker: {name} must be in [0, 1], got {thr}')
        if max_missed_frames < 0:
            raise ValueError(f'LaGSRuntimeTracker: max_missed_frames must be >= 0, got {max_missed_frames}')
        if first_id < 1:
            raise ValueError(
                f'LaGSRuntimeTracker: first_id must be >= 1 (0 means no instance), got {first_id}'
            )
        self.birth_score_thr = float(birth_score_thr)
        self.track_score_thr = float(track_score_thr)
        self.max_missed_frames = int(max_missed_frames)
        self.output_score_thr = float(output_score_thr)
        self.per_frame = bool(per_frame)
        self.fill_missed_with_prediction = bool(fill_missed_with_prediction)
        self.use_future_motion = bool(use_future_motion)
        self.first_id = int(first_id)
        self.grid = GridSpec.coerce(grid)
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Starts a new sequence: no tracks, ids restart at ``first_id``."""
        self.tracks: LaGSTrackInstances | None = None  # tracks as propagated into the current frame
        self.next_id = self.first_id
        self.frame_pose: Tensor | None = None  # (4, 4) frame2global of the latest propagated frame
        self.frame_timestamp: float | None = None  # seconds
        self.awaiting_update = False

    def _range(self, like: Tensor) -> tuple[Tensor, Tensor]:
        """Grid corner and extent (3,) metres, computed in the dtype of ``like``."""
        return self.grid.min_tensor(like.device, like.dtype), self.grid.size_tensor(like.device, like.dtype)

    # ------------------------------------------------------------------ start of a frame
    def propagate(
        self, frame2global: Tensor, timestamp: float, sequence_start: bool = False
    ) -> LaGSTrackInstances | None:
        """Moves the live tracks into the frame that starts now.

        Args:
            frame2global: (4, 4) pose of this frame's query frame (``ego2global @ lidar2ego``).
            timestamp: this frame's time in seconds (for velocity * dt).
            sequence_start: the data's flag that this frame opens a new sequence (resets first).

        Returns:
            the track queries for the decoder (positions, boxes, history and remaining future steps in
            this frame; ``misses`` / ``age`` as of the previous frame), or None when there are none.
        """
        if sequence_start:
            self.reset()
        if self.awaiting_update:
            raise RuntimeError(
                'LaGSRuntimeTracker.propagate called twice without update(); call update(frame) after '
                'decoding each frame'
            )
        frame2global = torch.as_tensor(frame2global)
        if frame2global.shape != (4, 4):
            raise ValueError(f'frame2global must be (4, 4), got {tuple(frame2global.shape)}')
        timestamp = float(timestamp)
        if self.frame_timestamp is not None and timestamp < self.frame_timestamp:
            raise ValueError(
                f'LaGSRuntimeTracker: timestamp {timestamp} s is before the previous frame '
                f'({self.frame_timestamp} s) within one sequence; frames must come in order, and a new '
                'sequence must be flagged with sequence_start=True'
            )
        prev_pose, prev_time = self.frame_pose, self.frame_timestamp
        self.frame_pose, self.frame_timestamp = frame2global, timestamp
        self.awaiting_update = True
        if self.per_frame or self.tracks is None or len(self.tracks) == 0:
            self.tracks = None
            return None
        self.tracks = self.move(self.tracks, prev_pose, frame2global, timestamp - prev_time)
        return self.tracks

    def move(
        self, tracks: LaGSTrackInstances, prev2global: Tensor, cur2global: Tensor, dt: float
    ) -> LaGSTrackInstances:
        """Motion (predicted step or velocity * dt) in the previous frame, then ego compensation."""
        pose = relative_pose(prev2global, cur2global)
        boxes = tracks.boxes
        motion = boxes[:, 7:9] * dt
        if self.use_future_motion:
            has_step = tracks.future_valid[:, 0:1]
            motion = torch.where(has_step, tracks.future_motion[:, 0], motion)
        lo, size = self._range(boxes)
        ref_m = lo + tracks.ref_points * size
        shift = torch.cat([motion, motion.new_zeros(len(tracks), 1)], -1)
        moved_boxes = torch.cat([boxes[:, :3] + shift, boxes[:, 3:]], -1)
        ref_next = (transform_points(ref_m + shift, pose) - lo) / size
        # The consumed step leaves the buffer; later steps move up one slot.
        future = rotate_xy(tracks.future_motion, pose)
        future = torch.cat([future[:, 1:], torch.zeros_like(future[:, :1])], 1)
        future_valid = torch.cat(
            [tracks.future_valid[:, 1:], torch.zeros_like(tracks.future_valid[:, :1])], 1
        )
        return tracks.replace(
            ref_points=ref_next,
            boxes=transform_boxes(moved_boxes, pose),
            hist_boxes=transform_boxes(tracks.hist_boxes, pose),
            future_motion=future,
            future_valid=future_valid,
        )

    # ------------------------------------------------------------------ end of a frame
    def update(self, frame: LaGSTrackInstances) -> LaGSTrackerOutput:
        """Birth, survival and outputs of the frame begun by the last :meth:`propagate`.

        Args:
            frame: the decoded (and refined) queries of this frame: first the propagated tracks in the
                order ``propagate`` returned them (same ids), then the new detections (ids -1).

        Returns:
            the reported tracks and their rows in ``frame``.
        """
        if not self.awaiting_update:
            raise RuntimeError('LaGSRuntimeTracker.update called without propagate() for this frame')
        prev = self.tracks
        num_tracks = 0 if prev is None else len(prev)
        if len(frame) < num_tracks:
            raise ValueError(
                f'LaGSRuntimeTracker.update: frame has {len(frame)} queries, fewer than the {num_tracks} '
                'propagated tracks it must start with'
            )
        dev = frame.device
        is_track = torch.arange(len(frame), device=dev) < num_tracks
        if prev is not None and not torch.equal(frame.ids[:num_tracks], prev.ids.to(dev)):
            raise ValueError(
                'LaGSRuntimeTracker.update: the first rows of frame must be the propagated tracks in '
                f'order, ids {prev.ids.tolist()}, got {frame.ids[:num_tracks].tolist()}'
            )
        if (frame.ids[num_tracks:] != UNBORN_ID).any():
            raise ValueError(
                f'LaGSRuntimeTracker.update: new detections must have id {UNBORN_ID}, got '
                f'{frame.ids[num_tracks:].tolist()}'
            )

        seen = frame.scores > self.track_score_thr
        misses = torch.zeros_like(frame.misses)
        age = torch.zeros_like(frame.age)
        if prev is not None:
            misses[:num_tracks] = torch.where(seen[:num_tracks], 0, prev.misses.to(dev) + 1)
            age[:num_tracks] = prev.age.to(dev)
            if self.fill_missed_with_prediction:
                frame = self._fill_missed(frame, prev, ~seen[:num_tracks])
        alive = is_track & (misses <= self.max_missed_frames)
        born = ~is_track & (frame.scores > self.birth_score_thr)
        ids = frame.ids.clone()
        num_born = int(born.sum())
        ids[born] = torch.arange(self.next_id, self.next_id + num_born, dtype=ids.dtype, device=dev)
        self.next_id += num_born

        keep = (alive | born).nonzero().squeeze(1)
        state = frame.replace(ids=ids, misses=misses, age=age + 1)[keep]
        out_rows = (state.scores > self.output_score_thr).nonzero().squeeze(1)
        self.tracks = None if self.per_frame or len(state) == 0 else state
        self.awaiting_update = False
        return LaGSTrackerOutput(state[out_rows], keep[out_rows])

    @staticmethod
    def _fill_missed(
        frame: LaGSTrackInstances, prev: LaGSTrackInstances, missed: Tensor
    ) -> LaGSTrackInstances:
        """Unseen tracks keep their propagated (predicted) box and remaining predicted steps."""
        num = len(prev)
        m = missed.to(frame.device)

        def pick(new: Tensor, old: Tensor) -> Tensor:
            mask = m.view(-1, *([1] * (new.dim() - 1)))
            return torch.cat([torch.where(mask, old.to(new), new[:num]), new[num:]], 0)

        boxes = pick(frame.boxes, prev.boxes)
        hist_boxes = frame.hist_boxes.clone()
        # The memory's latest slot holds the position an unseen track is believed to be at.
        rows = m.nonzero().squeeze(1)
        hist_boxes[rows, -1] = boxes[rows]
        return frame.replace(
            boxes=boxes,
            ref_points=pick(frame.ref_points, prev.ref_points),
            hist_boxes=hist_boxes,
            future_motion=pick(frame.future_motion, prev.future_motion),
            future_valid=pick(frame.future_valid, prev.future_valid),
        )
