"""LaGSRuntimeTracker, the release's bookkeeping: slot order, frame_shift, recording, birth, ids,
survival, reset, motion and ego update, box output, Per-Frame mode (the fixture replay:
tests/parity/test_tracker.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from mmdet3d.registry import MODELS

from lags.models.trackers import LaGSRuntimeTracker, LaGSTrackFrame
from lags.structures import GridSpec, LaGSTrackInstances, transform_points
from tests.structures._tracks import LO, OCC_RANGE, SIZE, detections, pose, redetect

GRID = GridSpec(OCC_RANGE, (0.4, 0.4, 0.4))

EYE = torch.eye(4, dtype=torch.float64)
FAR = [[9.0, 9.0, 0.5]]  # where the weak fresh detection queries are
F32_04 = float(np.float32(0.4))  # a refined score of exactly float32(0.4)


def _tracker(**kw) -> LaGSRuntimeTracker:
    kw.setdefault('first_id', 0)  # the release's numbering (the configs: 1)
    return MODELS.build(dict(type='LaGSRuntimeTracker', grid=GRID, **kw))


def _update(tr, tracks, dets, track_centres=(), track_scores=(), motion=None, refine=True):
    """One frame: fresh detection slots ``dets`` (their head outputs too), then the tracks with the
    head's (= refined) outputs at ``track_centres`` / ``track_scores``; ``motion`` (Q, F, 3) the
    refiner's predicted steps (default none, zero)."""
    slots = tr.slots(dets, tracks)
    head = (
        dets
        if tracks is None
        else LaGSTrackInstances.cat([dets, redetect(tracks, track_centres, track_scores)])
    )
    head = head.replace(future_motion=torch.zeros_like(head.future_motion))
    refined = None
    if refine:
        refined = head.replace(future_valid=torch.ones_like(head.future_valid))
        if motion is not None:
            refined = refined.replace(future_motion=torch.as_tensor(motion, dtype=torch.float64))
    return tr.update(LaGSTrackFrame(slots, head, refined))


def _steps(num: int, dx: float, num_future: int = 8) -> torch.Tensor:
    """(num, F, 3) predicted steps of dx, 2 dx, 3 dx ... metres along x."""
    steps = torch.zeros(num, num_future, 3, dtype=torch.float64)
    steps[..., 0] = dx * torch.arange(1, num_future + 1, dtype=torch.float64)
    return steps


def test_slots_are_detection_queries_first_and_every_new_slot_takes_an_id():
    tr = _tracker()
    assert tr.propagate(EYE, 0.0, sequence_start=True) is None
    dets = detections([[0.0, 0, 0], [5.0, 0, 0], [10.0, 0, 0], [15.0, 0, 0]], [0.41, F32_04, 0.39, 0.95])
    out = _update(tr, None, dets)
    # Ids in slot order, active or not; ids start at 0 (the release's first id).
    assert out.state.ids.tolist() == [0, 1, 2, 3] and tr.next_id == 4
    assert out.recorded.tolist() == [True, True, False, True]  # >= 0.4
    assert out.active.tolist() == [True, False, False, True]  # > 0.4 in float32
    assert out.output_mask.tolist() == [True, True, False, True]  # > 0.2 after recording
    assert out.track_query_mask.tolist() == [True, False, False, True]
    assert out.frame_index.tolist() == [0, 1, 3] and out.instances.ids.tolist() == [0, 1, 3]
    assert out.kept.tolist() == [True, False, False, True]
    assert tr.tracks.ids.tolist() == [0, 3]

    tracks = tr.propagate(EYE, 0.5)
    out = _update(
        tr, tracks, detections([[20.0, 0, 0], [25.0, 0, 0]], [0.9, 0.1]), tracks.boxes[:, :3], [0.9, 0.9]
    )
    # The two fresh queries take ids 4 and 5 first, then the tracks keep theirs.
    assert out.state.ids.tolist() == [4, 5, 0, 3]
    assert tr.tracks.ids.tolist() == [4, 0, 3]  # kept in slot order: the newborn before older tracks


def test_frame_shift_resets_every_slot_and_only_recorded_slots_take_the_refined_outputs():
    tr = _tracker(shifted_score=0.01)
    tr.propagate(EYE, 0.0, sequence_start=True)
    _update(tr, None, detections([[0.0, 0.0, 0.5]], [0.9]), motion=_steps(1, 1.0))
    first_query = tr.tracks.query.clone()

    tracks = tr.propagate(EYE, 0.5)
    # A refined score of 0.3: between the output and the record threshold.
    out = _update(tr, tracks, detections(FAR, [0.05]), [[-20.0, 7.0, 0.5]], [0.3])
    assert out.scores_after_shift.tolist() == pytest.approx([0.01, 0.01])
    assert out.recorded.tolist() == [False, False] and out.active.tolist() == [False, False]
    assert out.output_mask.tolist() == [False, False]  # not reported, although 0.3 > 0.2
    track = out.state[1]
    assert float(track.scores) == pytest.approx(0.01) and (track.cls_logits == 0).all()
    torch.testing.assert_close(track.query, first_query)  # the feature of the last recorded frame
    # Not moved to the decoded box: on its predicted path (the history holds the decoded box).
    torch.testing.assert_close(track.boxes[0, :3], torch.tensor([1.0, 0.0, 0.5], dtype=torch.float64))
    torch.testing.assert_close(track.hist_boxes[0, -1, :2], torch.tensor([-20.0, 7.0], dtype=torch.float64))
    assert track.future_valid[0].tolist() == [True] * 7 + [False]
    assert track.misses.tolist() == [1]

    tracks = tr.propagate(EYE, 1.0)
    # The second predicted step (2 m) of the recorded frame: 1 + 2.
    torch.testing.assert_close(tracks.boxes[0, :2], torch.tensor([3.0, 0.0], dtype=torch.float64))
    # Recorded again: the refined outputs (and motion) replace the state.
    out = _update(tr, tracks, detections(FAR, [0.05]), [[2.5, 0.2, 0.5]], [0.8], motion=_steps(2, 3.0))
    assert out.recorded.tolist() == [False, True] and out.state.misses.tolist() == [0, 0]
    torch.testing.assert_close(out.state.boxes[1, :2], torch.tensor([2.5, 0.2], dtype=torch.float64))
    # The future is rebuilt from the recorded box: current position + cumulative xy motion.
    torch.testing.assert_close(
        out.state.future_boxes[1, :3, 0], torch.tensor([5.5, 11.5, 20.5], dtype=torch.float64)
    )
    torch.testing.assert_close(LO + out.state.future_ref_points[1] * SIZE, out.state.future_boxes[1, :, :3])


def test_exactly_float32_04_is_recorded_and_reported_but_ages():
    tr = _tracker()
    tr.propagate(EYE, 0.0, sequence_start=True)
    _update(tr, None, detections([[0.0, 0, 0.5]], [0.9]))
    tracks = tr.propagate(EYE, 0.5)
    out = _update(tr, tracks, detections(FAR, [0.0]), [[0.0, 0, 0.5]], [F32_04])
    assert out.recorded.tolist() == [False, True] and out.output_mask.tolist() == [False, True]
    assert out.active.tolist() == [False, False] and out.state.misses.tolist() == [0, 1]
    assert out.instances.ids.tolist() == [0] and out.kept.tolist() == [False, True]


def test_a_track_is_kept_while_it_missed_fewer_than_max_age_frames():
    tr = _tracker(max_age_since_update=7)
    tr.propagate(EYE, 0.0, sequence_start=True)
    _update(tr, None, detections([[0.0, 0.0, 0.5]], [0.9]), motion=torch.zeros(1, 8, 3))
    t = 0.0
    for k in range(1, 7):  # misses 1..6 keep the track
        t += 0.5
        tracks = tr.propagate(EYE, t)
        assert tracks is not None and tracks.ids.tolist() == [0]
        out = _update(tr, tracks, detections(FAR, [0.05]), [[0.0, 0.0, 0.5]], [0.3])
        assert out.state.misses.tolist()[-1] == k and out.kept.tolist()[-1]
    tracks = tr.propagate(EYE, t + 0.5)
    out = _update(tr, tracks, detections(FAR, [0.05]), [[0.0, 0.0, 0.5]], [0.3])
    assert out.state.misses.tolist()[-1] == 7 and not out.kept.tolist()[-1]  # the 7th miss removes it
    assert tr.propagate(EYE, t + 1.0) is None


def test_birth_min_distance_refuses_a_second_id_next_to_an_active_track():
    for dist, born in ((None, [True, True, True]), (2.0, [False, True, True])):
        tr = _tracker(birth_min_distance=dist)
        tr.propagate(EYE, 0.0, sequence_start=True)
        _update(tr, None, detections([[0.0, 0.0, 0.5]], [0.9]))
        tracks = tr.propagate(EYE, 0.5)
        # fresh detections 1.5 m (a duplicate), 2.5 m and 6 m from the active track
        dets = detections([[1.5, 0.0, 0.5], [0.0, 2.5, 0.5], [6.0, 0.0, 0.5]], [0.9, 0.9, 0.9])
        out = _update(tr, tracks, dets, [[0.0, 0.0, 0.5]], [0.9])
        assert out.active.tolist()[:3] == born, dist
        assert out.output_mask.tolist()[:3] == born, dist  # a refused slot is not reported either
        assert out.active.tolist()[3] and out.state.ids.tolist()[3] == 0  # the track goes on
        # every fresh slot still takes an id (the release's numbering)
        assert out.state.ids.tolist()[:3] == [1, 2, 3]
    # an inactive track (score below track_score_thr) does not block a birth
    tr = _tracker(birth_min_distance=2.0)
    tr.propagate(EYE, 0.0, sequence_start=True)
    _update(tr, None, detections([[0.0, 0.0, 0.5]], [0.9]))
    out = _update(tr, tr.propagate(EYE, 0.5), detections([[1.0, 0.0, 0.5]], [0.9]), [[0.0, 0.0, 0.5]], [0.1])
    assert out.active.tolist() == [True, False]
    with pytest.raises(ValueError, match='birth_min_distance'):
        _tracker(birth_min_distance=0.0)


def test_an_active_frame_resets_the_miss_count():
    tr = _tracker(max_age_since_update=2)
    tr.propagate(EYE, 0.0, sequence_start=True)
    _update(tr, None, detections([[0.0, 0.0, 0.5]], [0.9]))
    for t, score, misses in ((1.0, 0.3, 1), (2.0, 0.7, 0), (3.0, 0.3, 1)):
        tracks = tr.propagate(EYE, t)
        out = _update(tr, tracks, detections(FAR, [0.0]), [[0.0, 0.0, 0.5]], [score])
        assert out.state.ids.tolist()[-1] == 0 and out.state.misses.tolist()[-1] == misses


def test_reset_at_sequence_start_clears_tracks_and_restarts_ids():
    tr = _tracker()
    tr.propagate(EYE, 0.0, sequence_start=True)
    _update(tr, None, detections([[0.0, 0, 0], [5.0, 0, 0]], [0.9, 0.8]))
    assert tr.tracks is not None and tr.next_id == 2
    # A new sequence: an earlier timestamp is fine, no tracks come back, ids start at 0 again.
    assert tr.propagate(pose(1.0, (100.0, 0.0, 0.0)), -5.0, sequence_start=True) is None
    out = _update(tr, None, detections([[1.0, 0, 0]], [0.9]))
    assert out.instances.ids.tolist() == [0]
    tr.reset()
    assert tr.tracks is None and tr.next_id == 0
    assert _tracker(first_id=1).next_id == 1
    assert LaGSRuntimeTracker(grid=GRID).first_id == 1  # ours: 0 is no instance


def test_motion_step_then_ego_update_moves_points_and_box_centres_only():
    """The reference point moves by the first predicted step in the previous frame (the step itself
    is not rotated), then every point is moved as a point; the box centres follow the points, the
    heading and velocity are not rotated (as the release)."""
    prev2global = pose(0.3, (100.0, 50.0, 0.0))
    cur2global = pose(0.8, (104.0, 53.0, 0.2))
    tr = _tracker()
    tr.propagate(prev2global, 0.0, sequence_start=True)
    centre = torch.tensor([[6.0, -3.0, 0.5]], dtype=torch.float64)
    det = detections(centre, [0.9], velocities=[[2.0, 1.0]])
    det = det.replace(
        boxes=torch.cat([det.boxes[:, :6], torch.tensor([[0.7, 2.0, 1.0]], dtype=torch.float64)], 1)
    )
    out = _update(tr, None, det, motion=_steps(1, 1.5))
    state = tr.tracks
    tracks = tr.propagate(cur2global, 0.5)
    moved = centre + torch.tensor([[1.5, 0.0, 0.0]], dtype=torch.float64)
    world = transform_points(moved, prev2global)
    torch.testing.assert_close(transform_points(LO + tracks.ref_points * SIZE, cur2global), world)
    torch.testing.assert_close(transform_points(tracks.boxes[:, :3], cur2global), world)
    torch.testing.assert_close(tracks.boxes[:, 3:], state.boxes[:, 3:])  # sizes, yaw, velocity kept
    # History and future points are moved as points (no motion step), their boxes follow.
    hist_world = transform_points(LO + state.hist_ref_points[0] * SIZE, prev2global)
    torch.testing.assert_close(
        transform_points(LO + tracks.hist_ref_points[0] * SIZE, cur2global), hist_world
    )
    torch.testing.assert_close(LO + tracks.hist_ref_points * SIZE, tracks.hist_boxes[..., :3])
    fut_world = transform_points(LO + state.future_ref_points[0] * SIZE, prev2global)
    torch.testing.assert_close(
        transform_points(LO + tracks.future_ref_points[0] * SIZE, cur2global), fut_world
    )
    torch.testing.assert_close(LO + tracks.future_ref_points * SIZE, tracks.future_boxes[..., :3])
    torch.testing.assert_close(tracks.future_motion, state.future_motion)  # not rotated, not shifted
    assert out.recorded.tolist() == [True]


def test_motion_step_off_keeps_the_reference_point():
    tr = _tracker(use_future_motion=False)
    tr.propagate(EYE, 0.0, sequence_start=True)
    _update(tr, None, detections([[0.0, 0.0, 0.5]], [0.9]), motion=_steps(1, 2.0))
    tracks = tr.propagate(EYE, 0.5)
    torch.testing.assert_close(tracks.boxes[0, :3], torch.tensor([0.0, 0.0, 0.5], dtype=torch.float64))


def test_without_a_refiner_the_head_decides_and_nothing_moves():
    tr = _tracker()
    tr.propagate(EYE, 0.0, sequence_start=True)
    out = _update(tr, None, detections([[1.0, 2.0, 0.5]], [0.7]), refine=False)
    assert out.recorded.tolist() == [True] and out.instances.ids.tolist() == [0]
    assert not out.state.future_valid.any() and (out.state.future_motion == 0).all()
    tracks = tr.propagate(EYE, 0.5)
    torch.testing.assert_close(tracks.boxes[0, :3], torch.tensor([1.0, 2.0, 0.5], dtype=torch.float64))


def test_box_output_ranks_reported_slots_by_score_within_the_range():
    tr = _tracker(max_reported_boxes=3, post_center_range=(-30.0, -30.0, -5.0, 30.0, 30.0, 5.0))
    tr.propagate(EYE, 0.0, sequence_start=True)
    centres = [[0.0, 0, 0], [5.0, 0, 0], [50.0, 0, 0], [10.0, 0, 0], [15.0, 0, 0], [20.0, 0, 0]]
    out = _update(tr, None, detections(centres, [0.5, 0.9, 0.95, 0.3, 0.7, 0.6]))
    # Reported: 0.5, 0.9, 0.95, 0.7, 0.6 (0.3 is not recorded: 0.01). Best 3: 0.95 (outside the
    # range, dropped), 0.9, 0.7.
    assert out.boxes.slots.tolist() == [1, 4] and out.boxes.ids.tolist() == [1, 4]
    assert out.boxes.scores.tolist() == pytest.approx([0.9, 0.7])
    assert out.boxes.labels.tolist() == [0, 0] and out.boxes.motion.shape == (2, 8, 3)
    torch.testing.assert_close(out.boxes.boxes, out.state.boxes[[1, 4]])
    assert out.frame_index.tolist() == [0, 1, 2, 4, 5]  # the merge paints every reported slot


def test_the_per_frame_baseline_is_not_a_mode_of_the_runtime_tracker():
    """One Per-Frame: LaGSAssociationTracker + LaGSPerFrameAssociator (tests/models/detectors)."""
    with pytest.raises(TypeError, match='per_frame'):
        _tracker(per_frame=True)


def test_protocol_errors_are_explained():
    tr = _tracker()
    dets = detections([[0.0, 0, 0]], [0.9])
    with pytest.raises(RuntimeError, match='without propagate'):
        _update(tr, None, dets)
    tr.propagate(EYE, 1.0, sequence_start=True)
    with pytest.raises(RuntimeError, match='twice'):
        tr.propagate(EYE, 1.0)
    with pytest.raises(TypeError, match='LaGSTrackFrame'):
        tr.update(dets)
    _update(tr, None, dets)
    with pytest.raises(ValueError, match='before the previous frame'):
        tr.propagate(EYE, 0.5)
    tracks = tr.propagate(EYE, 1.5)
    wrong = tracks.replace(ids=torch.tensor([7]))
    with pytest.raises(ValueError, match='propagated tracks in order'):
        tr.update(LaGSTrackFrame(tr.slots(dets, wrong), tr.slots(dets, wrong)))
    with pytest.raises(ValueError, match='fresh detection queries'):
        tr.update(LaGSTrackFrame(tr.slots(tracks, tracks), tr.slots(tracks, tracks)))
    slots = tr.slots(dets, tracks)
    with pytest.raises(ValueError, match='head has 1 slots'):
        tr.update(LaGSTrackFrame(slots, dets))
    with pytest.raises(ValueError, match='max_age_since_update'):
        LaGSRuntimeTracker(grid=GRID, max_age_since_update=0)
    with pytest.raises(ValueError, match='record_score_thr'):
        LaGSRuntimeTracker(grid=GRID, record_score_thr=1.5)
    with pytest.raises(ValueError, match='post_center_range'):
        LaGSRuntimeTracker(grid=GRID, post_center_range=(1.0, 0.0, 0.0, 0.0, 1.0, 1.0))
    with pytest.raises(ValueError, match='first_id'):
        LaGSRuntimeTracker(grid=GRID, first_id=-1)
    with pytest.raises(TypeError, match='grid'):
        LaGSRuntimeTracker(birth_score_thr=0.5)


def test_reference_points_are_normalised_over_the_grid_in_the_track_dtype():
    # A small off-centre grid: x in [0, 8], y in [-2, 2], z in [0, 1] m. A track at (4, 1, 0.5) m
    # predicted to move 2 m along x is at (6, 1, 0.5) m: reference point (0.75, 0.75, 0.5).
    grid = dict(range=(0.0, -2.0, 0.0, 8.0, 2.0, 1.0), voxel_size=(0.5, 0.5, 0.5))
    tr = MODELS.build(dict(type='LaGSRuntimeTracker', grid=grid))
    assert tr.grid == GridSpec(**grid)
    tr.propagate(EYE, 0.0, sequence_start=True)
    det = detections([[4.0, 1.0, 0.5]], [0.9])
    # (4, 1, 0.5) m on this grid: ((4 - 0) / 8, (1 + 2) / 4, 0.5 / 1).
    det = det.replace(ref_points=torch.tensor([[0.5, 0.75, 0.5]], dtype=torch.float64))
    _update(tr, None, det, motion=_steps(1, 2.0))
    tracks = tr.propagate(EYE, 0.5)
    torch.testing.assert_close(tracks.boxes[0, :3], torch.tensor([6.0, 1.0, 0.5], dtype=torch.float64))
    torch.testing.assert_close(
        tracks.ref_points[0], torch.tensor([0.75, 0.75, 0.5], dtype=torch.float64), rtol=0, atol=1e-15
    )
