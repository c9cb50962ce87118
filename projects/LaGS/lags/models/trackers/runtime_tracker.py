"""Runtime tracker: track birth, survival, outputs and query propagation (stages 15 and 17).

Tracking by attention needs no association step: the decoder receives the previous frame's track
queries beside its learned detection queries, so each slot of the decoded set keeps its identity.
What is left is bookkeeping, done here on an explicit :class:`LaGSTrackInstances` state, as the
released LaGS test path does it (``base.py`` ``validation_step``, ``frame_summarization``,
``RunTimeTracker``, with PF-Track's ``frame_shift`` / ``update_reference_points`` / ``update_ego``):

* ``propagate`` (start of a frame) moves the tracks into the current frame: the reference point by
  the first predicted motion step (not rotated by the ego motion), then the ego update of the
  reference points and of the history / future points, box centres following those points (sizes,
  heading and velocity are left as they are);
* the caller builds the frame's slots, the fresh detection queries first, then the tracks in their
  order (:meth:`LaGSRuntimeTracker.slots`), runs the head and the refiner on them;
* ``update`` (end of a frame) does the rest:

  1. ``frame_shift`` for every slot: the history buffers append the head's outputs (the newest
     embedding is the refined one), and every slot's state is reset to its motion prediction:
     reference point / box := the first future step, score := ``shifted_score``, logits := 0; the
     motion and future buffers move up one step;
  2. a slot is *recorded* where the refined score >= ``record_score_thr``: only then the refined query,
     logits, score, box, reference point and motion replace the state and the future points are
     rebuilt; a track below it keeps the features of its last recorded frame;
  3. *active* (alive, or born for a new slot) where the state's score > ``track_score_thr`` /
     ``birth_score_thr``; *reported* where > ``output_score_thr``;
     (not in the release: with ``birth_min_distance`` a fresh slot near an active track is neither
     active nor reported);
  4. every slot without an id takes the next one, in slot order, active or not;
  5. ``update_active_tracks``: an active track's miss count is reset, an inactive track's grows; a
     track is kept while its miss count < ``max_age_since_update``.

Scores and every threshold comparison are float32 (as the release keeps them), whatever the dtype of
the geometry: a float64 score of exactly float32(0.4) must not pass ``> 0.4``.

A sequence starts when the data says so (``sequence_start`` of the frame's metadata, or ``reset()``),
never from timestamps or hidden attributes. One tracker serves one sample of the batch.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import NamedTuple

import torch
from mmdet3d.registry import MODELS
from torch import Tensor

from ...structures import GridSpec
from ...structures.ego_motion import relative_pose, transform_points
from ...structures.track_instances import UNBORN_ID, LaGSTrackInstances
from ...structures.tracker_state import TrackerStateMixin
from ..task_modules.box_coder_3d import decode_boxes_3d


class LaGSTrackFrame(NamedTuple):
    """One frame's slots as :meth:`LaGSRuntimeTracker.update` needs them (the same Q slots each).

    Attributes:
        slots: the state carried into the frame (:meth:`LaGSRuntimeTracker.slots`): fresh detection
            queries (ids -1) first, then the propagated tracks in their order.
        head: the head's (decoder's) outputs for those slots: ``query``, ``ref_points``, ``boxes``,
            ``cls_logits`` and ``scores`` (max sigmoid); its other fields are ignored.
        refined: the refiner's outputs (``query``, ``ref_points``, ``boxes``, ``cls_logits``,
            ``scores``, ``future_motion``); None: no refiner, the head's outputs decide and no motion
            is predicted.
    """

    slots: LaGSTrackInstances
    head: LaGSTrackInstances
    refined: LaGSTrackInstances | None = None


class LaGSTrackBoxes(NamedTuple):
    """The frame's box output (the release's ``TrackNMSFreeCoder.decode``), best score first.

    Attributes:
        slots: (k,) int64 slot of each box; ids (k,) int64 track ids; scores (k,) float32 track scores;
        labels: (k,) int64 thing-logit index (argmax of the logits, the decoder's class order);
        boxes: (k, 9) [x, y, z, l, w, h, yaw, vx, vy] metres / radians / m/s;
        motion: (k, F, 3) predicted per-step displacements, metres.
    """

    slots: Tensor
    ids: Tensor
    scores: Tensor
    labels: Tensor
    boxes: Tensor
    motion: Tensor


class LaGSTrackerOutput(NamedTuple):
    """What :meth:`LaGSRuntimeTracker.update` reports for one frame.

    Attributes:
        instances: the reported slots (score > ``output_score_thr``) in slot order, with their ids
            (ids >= ``first_id``); what the panoptic merge paints.
        frame_index: (K,) int64 slots of ``instances`` (rows of the frame passed to ``update``).
        state: all Q slots after the frame's bookkeeping (ids assigned, ``misses`` updated), before
            the dead ones are dropped.
        scores_after_shift: (Q,) the scores ``frame_shift`` left (``shifted_score``).
        recorded / active / output_mask / track_query_mask / kept: (Q,) bool decisions (see the module
            docstring); ``track_query_mask`` marks the tracks of the frame (old ones and the born).
        boxes: the box output (:class:`LaGSTrackBoxes`).
    """

    instances: LaGSTrackInstances
    frame_index: Tensor
    state: LaGSTrackInstances | None = None
    scores_after_shift: Tensor | None = None
    recorded: Tensor | None = None
    active: Tensor | None = None
    output_mask: Tensor | None = None
    track_query_mask: Tensor | None = None
    kept: Tensor | None = None
    boxes: LaGSTrackBoxes | None = None


def _rows(mask: Tensor, like: Tensor) -> Tensor:
    """(Q,) mask viewed to broadcast over ``like`` (Q, ...)."""
    return mask.view(-1, *([1] * (like.dim() - 1)))


def instances_from_decoded(
    decoded: dict,
    tracks: LaGSTrackInstances | None,
    num_history: int = 3,
    num_future: int = 8,
) -> LaGSTrackInstances:
    """The decoded queries of a batch-1 frame as track instances, propagated tracks first (the
    decoder's box codes decoded into metric boxes).

    Args:
        decoded: ``TrackOccDecoder.forward``'s result for one sample: ``inst_queries`` (1, Q, C),
            ``inst_ref_points`` (1, Q, 3), ``num_track_queries`` Q_t and the last layer's
            ``inst_boxes`` (1, Q, 10) codes and ``inst_cls_logits`` (1, Q, K).
        tracks: the Q_t tracks that were propagated into the decoder (None: none); they keep
            their ids, ages and buffers and take the decoded query, box and logits (the head's
            outputs of this frame; the runtime tracker decides what the tracks carry on).
        num_history / num_future: buffer sizes of the fresh detections (PF-Track: 3 / 8).
    """
    num_tracks = decoded['num_track_queries']
    query, ref = decoded['inst_queries'][0], decoded['inst_ref_points'][0]
    last = decoded['layers'][-1]
    boxes = decode_boxes_3d(last['inst_boxes'][0].float())
    logits = last['inst_cls_logits'][0].float()
    dets = LaGSTrackInstances.from_detections(
        query[num_tracks:],
        ref[num_tracks:],
        boxes[num_tracks:],
        logits[num_tracks:],
        num_history,
        num_future,
    )
    if tracks is None:
        return dets
    if len(tracks) != num_tracks:
        raise ValueError(
            f'{len(tracks)} tracks were propagated but the decoder has {num_tracks} track queries'
        )
    decoded_tracks = tracks.replace(
        query=query[:num_tracks],
        ref_points=ref[:num_tracks],
        boxes=boxes[:num_tracks],
        cls_logits=logits[:num_tracks],
        scores=logits[:num_tracks].sigmoid().amax(-1),
    )
    return LaGSTrackInstances.cat([decoded_tracks, dets])


@MODELS.register_module()
class LaGSRuntimeTracker(TrackerStateMixin):
    """Track life cycle and propagation for one sample (see the module docstring for the protocol).

    Args:
        grid: the voxel grid (``GridSpec`` or its config dict); reference points are normalised over
            its range.
        birth_score_thr: a new slot starts a track when its score exceeds this (release: 0.4, the
            ``score_threshold`` that also keeps tracks alive).
        track_score_thr: a track is active in a frame when its score exceeds this (release: 0.4).
        record_score_thr: a slot's refined outputs replace its state where its refined score is at
            least this (release: 0.4).
        output_score_thr: slots reported in a frame need a score above this (release: 0.2).
        max_age_since_update: a track is kept while its consecutive inactive frames are fewer than
            this (release: 7).
        shifted_score: the score ``frame_shift`` gives every slot before the refined outputs are
            recorded (release: 0.01, the never-written future score + 0.01).
        first_id: the first track id of a sequence; ids restart per sequence. The release counts from
            0; ours from 1 (``pano_inst`` 0 = no instance), i.e. our id = the release's id + 1.
        max_reported_boxes: the box output keeps the best this many reported slots (release: 150).
        post_center_range: [x0, y0, z0, x1, y1, z1] metres: reported boxes need their centre inside
            (release: [-61.2, -61.2, -10, 61.2, 61.2, 10]).
        use_future_motion: move a track's reference point by its first predicted motion step before
            the head (release: True).
        birth_min_distance: metres, or None (release: None, no such rule). A fresh detection slot
            whose reference point lies within this xy distance of an active track's is neither born
            nor reported in that frame: the object already has its track, and a second id on it
            would split its voxels (the duplicate that tracking by attention removes only with long
            clip training; docs/tracking.md, "The CPU benchmark").

    The Per-Frame baseline is not a mode of this tracker: it is ``LaGSAssociationTracker`` with
    ``LaGSPerFrameAssociator`` (the single-frame merge, fresh ids every frame).
    """

    def __init__(
        self,
        grid: GridSpec | Mapping,
        birth_score_thr: float = 0.4,
        track_score_thr: float = 0.4,
        record_score_thr: float = 0.4,
        output_score_thr: float = 0.2,
        max_age_since_update: int = 7,
        shifted_score: float = 0.01,
        first_id: int = 1,
        max_reported_boxes: int = 150,
        post_center_range: Sequence[float] = (-61.2, -61.2, -10.0, 61.2, 61.2, 10.0),
        use_future_motion: bool = True,
        birth_min_distance: float | None = None,
    ) -> None:
        if birth_min_distance is not None and not birth_min_distance > 0:
            raise ValueError(
                f'LaGSRuntimeTracker: birth_min_distance must be > 0 metres or None, got {birth_min_distance}'
            )
        for name, thr in (
            ('birth_score_thr', birth_score_thr),
            ('track_score_thr', track_score_thr),
            ('record_score_thr', record_score_thr),
            ('output_score_thr', output_score_thr),
            ('shifted_score', shifted_score),
        ):
            if not 0.0 <= thr <= 1.0:
                raise ValueError(f'LaGSRuntimeTracker: {name} must be in [0, 1], got {thr}')
        if max_age_since_update < 1:
            raise ValueError(
                f'LaGSRuntimeTracker: max_age_since_update must be >= 1, got {max_age_since_update}'
            )
        if first_id < 0:
            raise ValueError(f'LaGSRuntimeTracker: first_id must be >= 0, got {first_id}')
        if max_reported_boxes < 1:
            raise ValueError(f'LaGSRuntimeTracker: max_reported_boxes must be >= 1, got {max_reported_boxes}')
        post_center_range = tuple(float(v) for v in post_center_range)
        if len(post_center_range) != 6 or any(
            lo > hi for lo, hi in zip(post_center_range[:3], post_center_range[3:])
        ):
            raise ValueError(
                'LaGSRuntimeTracker: post_center_range must be [x0, y0, z0, x1, y1, z1] with x0 <= x1 ..., '
                f'got {list(post_center_range)}'
            )
        self.birth_score_thr = float(birth_score_thr)
        self.track_score_thr = float(track_score_thr)
        self.record_score_thr = float(record_score_thr)
        self.output_score_thr = float(output_score_thr)
        self.max_age_since_update = int(max_age_since_update)
        self.shifted_score = float(shifted_score)
        self.first_id = int(first_id)
        self.max_reported_boxes = int(max_reported_boxes)
        self.post_center_range = post_center_range
        self.use_future_motion = bool(use_future_motion)
        self.birth_min_distance = None if birth_min_distance is None else float(birth_min_distance)
        self.grid = GridSpec.coerce(grid)
        self.reset()

    # ------------------------------------------------------------------ state
    #: What the tracker carries between frames (``get_state`` / ``set_state``); the rest is config.
    state_attrs = ('tracks', 'next_id', 'frame_pose', 'frame_timestamp', 'awaiting_update')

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
            timestamp: this frame's time in seconds (frames of a sequence must come in order).
            sequence_start: the data's flag that this frame opens a new sequence (resets first).

        Returns:
            the track queries for the head (query of the last recorded frame, reference points,
            boxes, history and future in this frame), or None when there are none.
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
        if self.tracks is None or len(self.tracks) == 0:
            self.tracks = None
            return None
        self.tracks = self.move(self.tracks, prev_pose, frame2global, timestamp - prev_time)
        return self.tracks

    def move(
        self, tracks: LaGSTrackInstances, prev2global: Tensor, cur2global: Tensor, dt: float | None = None
    ) -> LaGSTrackInstances:
        """The first predicted motion step on the reference point, then the ego update.

        PF-Track's ``update_reference_points`` then ``update_ego``: the step is added in the previous
        frame (it is not rotated); reference points, history and future points are moved as points
        into the current frame and each box centre is set to its point. Sizes, heading and velocity
        stay as they are, as in the release. ``dt`` (seconds) is not used.
        """
        lo, size = self._range(tracks.ref_points)
        ref = tracks.ref_points
        if self.use_future_motion:
            step = tracks.future_motion[:, 0, :2].to(ref) / size[:2]
            ref = torch.cat([ref[:, :2] + step, ref[:, 2:]], -1)
        pose = relative_pose(prev2global, cur2global)

        def to_current(points01: Tensor) -> Tensor:
            return (transform_points(lo + points01 * size, pose) - lo) / size

        def centred(boxes: Tensor, points01: Tensor) -> Tensor:
            return torch.cat([lo + points01 * size, boxes[..., 3:]], -1)

        ref = to_current(ref)
        hist = to_current(tracks.hist_ref_points)
        future = to_current(tracks.future_ref_points)
        return tracks.replace(
            ref_points=ref,
            boxes=centred(tracks.boxes, ref),
            hist_ref_points=hist,
            hist_boxes=centred(tracks.hist_boxes, hist),
            future_ref_points=future,
            future_boxes=centred(tracks.future_boxes, future),
        )

    def slots(self, detections: LaGSTrackInstances, tracks: LaGSTrackInstances | None) -> LaGSTrackInstances:
        """The frame's slots as the release orders them: the fresh detection queries, then the tracks."""
        return detections if tracks is None else LaGSTrackInstances.cat([detections, tracks])

    # ------------------------------------------------------------------ end of a frame
    def frame_shift(self, slots: LaGSTrackInstances, head: LaGSTrackInstances) -> LaGSTrackInstances:
        """PF-Track's ``frame_shift``: the head's outputs enter the history, every slot is reset to its
        motion prediction (reference point and box of the first future step, ``shifted_score``, zero
        logits) and the motion / future buffers move up one step (the last one empty)."""
        state = slots.push_history(head)

        def shift(buf: Tensor) -> Tensor:
            return torch.cat([buf[:, 1:], torch.zeros_like(buf[:, :1])], 1)

        return state.replace(
            ref_points=state.future_ref_points[:, 0],
            boxes=state.future_boxes[:, 0],
            scores=torch.full_like(state.scores, self.shifted_score),
            cls_logits=torch.zeros_like(state.cls_logits),
            future_motion=shift(state.future_motion),
            future_ref_points=shift(state.future_ref_points),
            future_boxes=shift(state.future_boxes),
            future_valid=shift(state.future_valid),
        )

    def record(
        self, state: LaGSTrackInstances, cache: LaGSTrackInstances, recorded: Tensor
    ) -> LaGSTrackInstances:
        """``frame_summarization``: the recorded slots take the refined outputs and rebuild their future
        points (the current point / box plus the cumulative xy motion)."""
        lo, size = self._range(state.ref_points)
        motion = cache.future_motion.to(state.future_motion)
        travel = torch.cumsum(motion[..., :2], 1)  # (Q, F, 2) metres from the current position
        ref = cache.ref_points.to(state.ref_points)
        boxes = cache.boxes.to(state.boxes)
        fut_ref = ref[:, None].repeat(1, state.num_future, 1)
        fut_ref = torch.cat([fut_ref[..., :2] + travel / size[:2], fut_ref[..., 2:]], -1)
        fut_boxes = boxes[:, None].repeat(1, state.num_future, 1)
        fut_boxes = torch.cat([fut_boxes[..., :2] + travel, fut_boxes[..., 2:]], -1)
        new = dict(
            query=cache.query,
            cls_logits=cache.cls_logits,
            scores=cache.scores,
            future_motion=motion,
            boxes=boxes,
            ref_points=ref,
            future_ref_points=fut_ref,
            future_boxes=fut_boxes,
            future_valid=cache.future_valid,
        )
        out = {}
        for name, value in new.items():
            old = getattr(state, name)
            out[name] = torch.where(_rows(recorded, old), value.to(old), old)
        # The refined embedding replaces the head's in the newest history slot (PF-Track's history
        # reasoning), recorded or not.
        hist_query = state.hist_query.clone()
        hist_query[:, -1] = cache.query.to(hist_query)
        return state.replace(hist_query=hist_query, **out)

    def update(self, frame: LaGSTrackFrame) -> LaGSTrackerOutput:
        """Bookkeeping of the frame begun by the last :meth:`propagate` (see the module docstring).

        Args:
            frame: the frame's slots, the head's and the refiner's outputs (:class:`LaGSTrackFrame`).

        Returns:
            the reported slots, the decisions, the box output.
        """
        if not self.awaiting_update:
            raise RuntimeError('LaGSRuntimeTracker.update called without propagate() for this frame')
        if not isinstance(frame, LaGSTrackFrame):
            raise TypeError(
                'LaGSRuntimeTracker.update needs a LaGSTrackFrame(slots, head, refined), got '
                f'{type(frame).__name__}'
            )
        slots, head, refined = frame
        prev = self.tracks
        num_tracks = 0 if prev is None else len(prev)
        num = len(slots)
        for name, part in (('head', head), ('refined', refined)):
            if part is not None and len(part) != num:
                raise ValueError(f'LaGSRuntimeTracker.update: {name} has {len(part)} slots, slots has {num}')
        if num < num_tracks:
            raise ValueError(
                f'LaGSRuntimeTracker.update: the frame has {num} slots, fewer than the {num_tracks} '
                'propagated tracks it must end with'
            )
        num_dets = num - num_tracks
        if prev is not None and not torch.equal(slots.ids[num_dets:], prev.ids.to(slots.device)):
            raise ValueError(
                'LaGSRuntimeTracker.update: the last slots must be the propagated tracks in order, ids '
                f'{prev.ids.tolist()}, got {slots.ids[num_dets:].tolist()}'
            )
        if (slots.ids[:num_dets] != UNBORN_ID).any():
            raise ValueError(
                f'LaGSRuntimeTracker.update: the fresh detection queries (first slots) must have id '
                f'{UNBORN_ID}, got {slots.ids[:num_dets].tolist()}'
            )
        cache = refined
        if cache is None:
            # No refiner: the head decides and predicts no motion.
            cache = head.replace(
                future_motion=torch.zeros_like(head.future_motion),
                future_valid=torch.zeros_like(head.future_valid),
            )
        dev = slots.device
        state = self.frame_shift(slots, head)
        scores_after_shift = state.scores.float()
        # float32 comparisons, as the release (a float32 0.4 is recorded and reported, not active).
        recorded = cache.scores.float() >= self.record_score_thr
        state = self.record(state, cache, recorded)
        scores = state.scores.float()
        is_track = torch.arange(num, device=dev) >= num_dets
        active = torch.where(is_track, scores > self.track_score_thr, scores > self.birth_score_thr)
        output_mask = scores > self.output_score_thr
        if self.birth_min_distance is not None:
            covered = self.covered_by_tracks(state.ref_points, ~is_track, is_track & active)
            active, output_mask = active & ~covered, output_mask & ~covered

        ids = state.ids.clone()
        new = ids < 0
        num_new = int(new.sum())
        ids[new] = torch.arange(self.next_id, self.next_id + num_new, dtype=ids.dtype, device=dev)
        self.next_id += num_new
        track_query_mask = is_track | (new & active)

        misses = torch.where(active, torch.zeros_like(state.misses), state.misses)
        aging = track_query_mask & ~active
        misses = torch.where(aging, misses + 1, misses)
        kept = active | (aging & (misses < self.max_age_since_update))
        state = state.replace(ids=ids, misses=misses, age=state.age + 1)

        boxes = self.decode_boxes(state, output_mask)
        keep = kept.nonzero().squeeze(1)
        self.tracks = None if len(keep) == 0 else state[keep]
        self.awaiting_update = False
        out_rows = output_mask.nonzero().squeeze(1)
        return LaGSTrackerOutput(
            instances=state[out_rows],
            frame_index=out_rows,
            state=state,
            scores_after_shift=scores_after_shift,
            recorded=recorded,
            active=active,
            output_mask=output_mask,
            track_query_mask=track_query_mask,
            kept=kept,
            boxes=boxes,
        )

    def covered_by_tracks(self, ref_points: Tensor, candidates: Tensor, tracks: Tensor) -> Tensor:
        """(Q,) bool: the ``candidates`` whose reference point lies within ``birth_min_distance``
        (xy, metres) of one of the ``tracks``' (``ref_points`` (Q, 3) in [0, 1] over the grid;
        ``candidates`` / ``tracks`` (Q,) bool)."""
        size = self.grid.size_tensor(ref_points.device, torch.float64)[:2]
        xy = ref_points[:, :2].double() * size  # metres from the grid corner
        dist = torch.cdist(xy[candidates], xy[tracks])  # (C, T)
        covered = torch.zeros_like(candidates)
        if dist.numel():
            covered[candidates] = (dist < self.birth_min_distance).any(1)
        return covered

    def decode_boxes(self, state: LaGSTrackInstances, output_mask: Tensor) -> LaGSTrackBoxes:
        """The release's ``TrackNMSFreeCoder.decode``: the reported slots ranked by track score, the best
        ``max_reported_boxes``, label = argmax of the logits, centres inside ``post_center_range``."""
        scores = state.scores.float()
        ranked = torch.where(output_mask, scores, torch.full_like(scores, float('-inf')))
        _, order = ranked.topk(min(self.max_reported_boxes, len(state)))
        boxes = state.boxes[order]
        rng = torch.tensor(self.post_center_range, dtype=boxes.dtype, device=boxes.device)
        inside = (boxes[:, :3] >= rng[:3]).all(1) & (boxes[:, :3] <= rng[3:]).all(1)
        order = order[inside & torch.isfinite(ranked[order])]
        labels = state.cls_logits[order].sigmoid().argmax(-1) if state.num_classes else state.ids[order] * 0
        return LaGSTrackBoxes(
            slots=order,
            ids=state.ids[order],
            scores=scores[order],
            labels=labels,
            boxes=state.boxes[order],
            motion=state.future_motion[order],
        )
