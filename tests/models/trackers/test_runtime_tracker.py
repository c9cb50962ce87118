"""LaGSRuntimeTracker: id persistence, survival, thresholds, reset, ego motion, Per-Frame mode."""

from __future__ import annotations

import pytest
import torch
from mmdet3d.registry import MODELS

from lags.models.trackers import LaGSRuntimeTracker, LaGSTrackInstances, transform_points
from lags.structures import GridSpec

from ._helpers import LO, OCC_RANGE, SIZE, detections, pose, redetect

GRID = GridSpec(OCC_RANGE, (0.4, 0.4, 0.4))

EYE = torch.eye(4, dtype=torch.float64)


def _tracker(**kw) -> LaGSRuntimeTracker:
    return MODELS.build(dict(type='LaGSRuntimeTracker', grid=GRID, **kw))


def _frame(tracks, track_centres, track_scores, dets):
    """Decoder stand-in: the propagated tracks re-detected, followed by new detections."""
    if tracks is None:
        return dets
    return LaGSTrackInstances.cat([redetect(tracks, track_centres, track_scores), dets])


def test_moving_object_keeps_its_id_and_is_moved_by_velocity():
    tr = _tracker()
    assert tr.propagate(EYE, 0.0, sequence_start=True) is None
    out = tr.update(detections([[0.0, 0.0, 0.5]], [0.9], velocities=[[5.0, 1.0]]))
    assert out.instances.ids.tolist() == [1]

    tracks = tr.propagate(EYE, 0.5)
    # Velocity 5, 1 m/s over 0.5 s; reference point and box centre moved alike.
    torch.testing.assert_close(tracks.boxes[0, :3], torch.tensor([2.5, 0.5, 0.5], dtype=torch.float64))
    torch.testing.assert_close(LO + tracks.ref_points[0] * SIZE, tracks.boxes[0, :3])
    far = detections([[30.0, 0.0, 0.5]], [0.1])  # a weak new detection: not born
    out = tr.update(_frame(tracks, [[2.6, 0.5, 0.5]], [0.8], far))
    assert out.instances.ids.tolist() == [1]
    assert out.frame_index.tolist() == [0]
    torch.testing.assert_close(out.instances.boxes[0, 0], torch.tensor(2.6, dtype=torch.float64))
    assert out.instances.age.tolist() == [2]


def test_missed_frames_within_the_limit_keep_the_id_then_the_track_dies():
    tr = _tracker(max_missed_frames=7)
    tr.propagate(EYE, 0.0, sequence_start=True)
    tr.update(detections([[0.0, 0.0, 0.5]], [0.9]))
    t = 0.0
    for k in range(1, 8):  # 7 frames with a score of 0.3 (below 0.4, above the output 0.2)
        t += 0.5
        tracks = tr.propagate(EYE, t)
        assert tracks is not None and tracks.ids.tolist() == [1]
        out = tr.update(_frame(tracks, [[0.0, 0.0, 0.5]], [0.3], detections([[9.0, 9.0, 0.5]], [0.05])))
        assert out.instances.ids.tolist() == [1] and out.instances.misses.tolist() == [k]
    tracks = tr.propagate(EYE, t + 0.5)
    out = tr.update(_frame(tracks, [[0.0, 0.0, 0.5]], [0.3], detections([[9.0, 9.0, 0.5]], [0.05])))
    assert len(out.instances) == 0  # 8th unseen frame: dead
    assert tr.propagate(EYE, t + 1.0) is None


def test_a_seen_frame_resets_the_miss_count():
    tr = _tracker(max_missed_frames=1)
    tr.propagate(EYE, 0.0, sequence_start=True)
    tr.update(detections([[0.0, 0.0, 0.5]], [0.9]))
    for t, score, misses in ((1.0, 0.3, 1), (2.0, 0.7, 0), (3.0, 0.3, 1)):
        tracks = tr.propagate(EYE, t)
        out = tr.update(_frame(tracks, [[0.0, 0.0, 0.5]], [score], detections([[5.0, 0, 0]], [0.0])))
        assert out.instances.ids.tolist() == [1] and out.instances.misses.tolist() == [misses]


def test_birth_and_output_thresholds():
    tr = _tracker(birth_score_thr=0.4, output_score_thr=0.2)
    tr.propagate(EYE, 0.0, sequence_start=True)
    dets = detections([[0.0, 0, 0], [5.0, 0, 0], [10.0, 0, 0], [15.0, 0, 0]], [0.41, 0.4, 0.39, 0.95])
    out = tr.update(dets)
    assert out.frame_index.tolist() == [0, 3]  # strictly above 0.4
    assert out.instances.ids.tolist() == [1, 2]  # in query order

    tracks = tr.propagate(EYE, 1.0)
    # Track 1 at 0.25: alive and reported; track 2 at 0.15: alive, not reported.
    out = tr.update(
        _frame(tracks, [[0.0, 0, 0], [15.0, 0, 0]], [0.25, 0.15], detections([[20.0, 0, 0]], [0.5]))
    )
    assert out.instances.ids.tolist() == [1, 3]
    assert out.frame_index.tolist() == [0, 2]
    assert tr.tracks.ids.tolist() == [1, 2, 3]


def test_reset_at_sequence_start_clears_tracks_and_restarts_ids():
    tr = _tracker()
    tr.propagate(EYE, 0.0, sequence_start=True)
    tr.update(detections([[0.0, 0, 0], [5.0, 0, 0]], [0.9, 0.8]))
    assert tr.tracks is not None and tr.next_id == 3
    # A new sequence: earlier timestamp is fine, no tracks come back, ids start at 1 again.
    assert tr.propagate(pose(1.0, (100.0, 0.0, 0.0)), -5.0, sequence_start=True) is None
    out = tr.update(detections([[1.0, 0, 0]], [0.9]))
    assert out.instances.ids.tolist() == [1]
    tr.reset()
    assert tr.tracks is None and tr.next_id == 1


def test_ids_are_unique_and_increasing_within_a_sequence():
    tr = _tracker()
    tr.propagate(EYE, 0.0, sequence_start=True)
    tr.update(detections([[0.0, 0, 0]], [0.9]))
    seen = [1]
    for t in range(1, 4):
        tracks = tr.propagate(EYE, float(t))
        # The old track vanishes (score 0) only when out of its survival window; new objects appear.
        out = tr.update(
            _frame(tracks, tracks.boxes[:, :3], [0.9] * len(tracks), detections([[10.0 * t, 0, 0]], [0.9]))
        )
        new = [i for i in out.instances.ids.tolist() if i not in seen]
        assert new == [seen[-1] + 1]
        seen += new
    assert seen == [1, 2, 3, 4]


def test_ego_motion_compensation_keeps_a_static_object_at_its_global_position():
    prev2global = pose(0.3, (100.0, 50.0, 0.0))
    cur2global = pose(0.8, (104.0, 53.0, 0.2))
    tr = _tracker()
    tr.propagate(prev2global, 0.0, sequence_start=True)
    centre = torch.tensor([[6.0, -3.0, 0.5]], dtype=torch.float64)
    tr.update(detections(centre, [0.9], velocities=[[0.0, 0.0]]))
    tracks = tr.propagate(cur2global, 0.5)
    world = transform_points(centre, prev2global)
    torch.testing.assert_close(transform_points(tracks.boxes[:, :3], cur2global), world)
    torch.testing.assert_close(transform_points(LO + tracks.ref_points * SIZE, cur2global), world)
    # Heading in the world is unchanged: yaw gains the frame's rotation difference 0.3 - 0.8.
    torch.testing.assert_close(tracks.boxes[0, 6], torch.tensor(-0.5, dtype=torch.float64))


def test_predicted_future_steps_move_and_keep_a_missed_track():
    tr = _tracker()
    tr.propagate(EYE, 0.0, sequence_start=True)
    det = detections([[0.0, 0.0, 0.5]], [0.9], velocities=[[100.0, 100.0]])  # velocity must be ignored
    steps = torch.zeros(1, det.num_future, 2, dtype=torch.float64)
    steps[0, :, 0] = torch.arange(1, det.num_future + 1, dtype=torch.float64)  # 1, 2, 3, ... m along x
    det = det.replace(future_motion=steps, future_valid=torch.ones(1, det.num_future, dtype=torch.bool))
    tr.update(det)

    tracks = tr.propagate(EYE, 0.5)
    torch.testing.assert_close(tracks.boxes[0, :2], torch.tensor([1.0, 0.0], dtype=torch.float64))
    torch.testing.assert_close(
        LO[0] + tracks.ref_points[0, 0] * SIZE[0], torch.tensor(1.0, dtype=torch.float64)
    )
    assert tracks.future_valid[0].tolist() == [True] * 7 + [False]
    torch.testing.assert_close(tracks.future_motion[0, 0, 0], torch.tensor(2.0, dtype=torch.float64))

    # Missed (score 0.3) and the decoder's box is elsewhere: the track stays on its predicted path.
    out = tr.update(_frame(tracks, [[-20.0, 7.0, 0.5]], [0.3], detections([[9.0, 9.0, 0]], [0.0])))
    torch.testing.assert_close(out.instances.boxes[0, :2], torch.tensor([1.0, 0.0], dtype=torch.float64))
    tracks = tr.propagate(EYE, 1.0)
    torch.testing.assert_close(tracks.boxes[0, :2], torch.tensor([3.0, 0.0], dtype=torch.float64))  # 1 + 2


def test_refiner_off_fallback_velocity_when_future_disabled():
    tr = _tracker(use_future_motion=False)
    tr.propagate(EYE, 0.0, sequence_start=True)
    det = detections([[0.0, 0.0, 0.5]], [0.9], velocities=[[2.0, 0.0]])
    det = det.replace(
        future_valid=torch.ones(1, det.num_future, dtype=torch.bool), future_motion=det.future_motion + 9
    )
    tr.update(det)
    tracks = tr.propagate(EYE, 2.0)
    torch.testing.assert_close(tracks.boxes[0, 0], torch.tensor(4.0, dtype=torch.float64))


def test_per_frame_baseline_gives_fresh_ids_every_frame():
    tr = _tracker(per_frame=True)
    assert tr.propagate(EYE, 0.0, sequence_start=True) is None
    assert tr.update(detections([[0.0, 0, 0], [5.0, 0, 0]], [0.9, 0.1])).instances.ids.tolist() == [1]
    assert tr.propagate(EYE, 0.5) is None  # nothing is propagated
    assert tr.update(detections([[0.1, 0, 0]], [0.9])).instances.ids.tolist() == [2]
    assert tr.propagate(EYE, 0.0, sequence_start=True) is None
    assert tr.update(detections([[0.1, 0, 0]], [0.9])).instances.ids.tolist() == [1]


def test_protocol_errors_are_explained():
    tr = _tracker()
    with pytest.raises(RuntimeError, match='without propagate'):
        tr.update(detections([[0.0, 0, 0]], [0.9]))
    tr.propagate(EYE, 1.0, sequence_start=True)
    with pytest.raises(RuntimeError, match='twice'):
        tr.propagate(EYE, 1.0)
    tr.update(detections([[0.0, 0, 0]], [0.9]))
    with pytest.raises(ValueError, match='before the previous frame'):
        tr.propagate(EYE, 0.5)
    tracks = tr.propagate(EYE, 1.5)
    wrong = redetect(tracks, tracks.boxes[:, :3], [0.9]).replace(ids=torch.tensor([7]))
    with pytest.raises(ValueError, match='propagated tracks in'):
        tr.update(wrong)
    with pytest.raises(ValueError, match='new detections must have id'):
        tr.update(LaGSTrackInstances.cat([tracks, tracks]))
    with pytest.raises(ValueError, match='max_missed_frames'):
        LaGSRuntimeTracker(grid=GRID, max_missed_frames=-1)
    with pytest.raises(ValueError, match='birth_score_thr'):
        LaGSRuntimeTracker(grid=GRID, birth_score_thr=1.5)
    with pytest.raises(TypeError, match='grid'):
        LaGSRuntimeTracker(birth_score_thr=0.5)


def test_reference_points_are_normalised_over_the_grid_in_the_track_dtype():
    # A small off-centre grid: x in [0, 8], y in [-2, 2], z in [0, 1] m. A track moved by 4 m/s for
    # 0.5 s to (6, 1, 0.5) m has reference point ((6 - 0) / 8, (1 + 2) / 4, 0.5 / 1) = (0.75, 0.75, 0.5).
    grid = dict(range=(0.0, -2.0, 0.0, 8.0, 2.0, 1.0), voxel_size=(0.5, 0.5, 0.5))
    tr = MODELS.build(dict(type='LaGSRuntimeTracker', grid=grid))
    assert tr.grid == GridSpec(**grid)
    tr.propagate(EYE, 0.0, sequence_start=True)
    det = detections([[4.0, 1.0, 0.5]], [0.9], velocities=[[4.0, 0.0]])
    # (4, 1, 0.5) m on this grid: ((4 - 0) / 8, (1 + 2) / 4, 0.5 / 1).
    tr.update(det.replace(ref_points=torch.tensor([[0.5, 0.75, 0.5]], dtype=torch.float64)))
    tracks = tr.propagate(EYE, 0.5)
    torch.testing.assert_close(tracks.boxes[0, :3], torch.tensor([6.0, 1.0, 0.5], dtype=torch.float64))
    torch.testing.assert_close(
        tracks.ref_points[0], torch.tensor([0.75, 0.75, 0.5], dtype=torch.float64), rtol=0, atol=1e-15
    )
