"""The association baselines on hand-made sequences (issue 13): crossing, occlusion, ego motion,
class change, and the parts (Hungarian gating, box fit, 3D IoU / GIoU, Kalman, mask warping)."""

from __future__ import annotations

import numpy as np
import pytest
from mmdet3d.registry import MODELS

from lags.models.trackers.associators import (
    AssocFrame,
    ConstantVelocityKalman,
    LaGSAB3DMOTAssociator,
    LaGSCTVISAssociator,
    LaGSLCAAssociator,
    LaGSMinVISAssociator,
    LaGSPerFrameAssociator,
    box_iou_3d,
    cosine_similarity,
    fit_box,
    instances_from_panoptic,
    mask_iou,
    match,
    relabel,
    warp_masks,
)
from lags.structures import GridSpec

from ._scenes import CAR, GRID, PEDESTRIAN, SHAPE, box_mask, frame, global_block_mask, pose

ALL = (
    'LaGSPerFrameAssociator',
    'LaGSMinVISAssociator',
    'LaGSCTVISAssociator',
    'LaGSLCAAssociator',
    'LaGSAB3DMOTAssociator',
)


def build(name: str, **kwargs):
    return MODELS.build(dict(type=name, grid=GRID, **kwargs))


def embed(obj: int, t: int) -> np.ndarray:
    """A per-object embedding with a little per-frame noise (cosine to its own object > 0.99)."""
    base = np.eye(8)[obj]
    return base + 0.01 * np.random.default_rng(10 * obj + t).standard_normal(8)


def crossing_sequence(num_frames: int = 8):
    """A drives +x in lane y [5, 7), B drives -x in lane y [7, 9): they meet and pass each other.

    Instance order is reversed every other frame. Yields (frame, [object of each row])."""
    for t in range(num_frames):
        a = box_mask(1 + t, 4 + t, 5, 7)
        b = box_mask(12 - t, 15 - t, 7, 9)
        rows = [0, 1] if t % 2 == 0 else [1, 0]
        masks = [(a, b)[r] for r in rows]
        yield (
            frame(masks, [CAR, CAR], pose(), start=t == 0, embeddings=np.stack([embed(r, t) for r in rows])),
            rows,
        )


@pytest.mark.parametrize('name', ALL[1:])
def test_two_objects_crossing_keep_their_ids(name):
    assoc = build(name)
    seen: dict[int, set] = {0: set(), 1: set()}
    for f, rows in crossing_sequence():
        ids = assoc.associate(f)
        for obj, tid in zip(rows, ids.tolist()):
            seen[obj].add(tid)
    assert len(seen[0]) == 1 and len(seen[1]) == 1 and seen[0] != seen[1], seen


def test_per_frame_gives_fresh_ids_every_frame():
    assoc = build('LaGSPerFrameAssociator')
    ids = [assoc.associate(f).tolist() for f, _ in crossing_sequence(3)]
    flat = sum(ids, [])
    assert len(set(flat)) == len(flat) == 6 and min(flat) >= 1


def occluded_sequence():
    """A car moving +1 voxel per frame, missing from frame 3 (occluded), back in frame 4."""
    for t in range(6):
        masks = [] if t == 3 else [box_mask(1 + t, 4 + t, 6, 8)]
        yield frame(masks, [CAR] * len(masks), pose(), start=t == 0)


def ids_over(assoc, frames) -> list[int]:
    return [int(i) for f in frames for i in assoc.associate(f)]


def test_ab3dmot_bridges_an_occlusion_within_max_age_lca_does_not():
    ab = ids_over(build('LaGSAB3DMOTAssociator', max_age=2), occluded_sequence())
    assert len(ab) == 5 and len(set(ab)) == 1, ab  # one track across the gap
    short = ids_over(build('LaGSAB3DMOTAssociator', max_age=0), occluded_sequence())
    assert short[:3] == [short[0]] * 3 and short[3] != short[0], short  # max-age 0: dropped in the gap
    lca = ids_over(build('LaGSLCAAssociator'), occluded_sequence())
    assert lca[:3] == [lca[0]] * 3 and lca[3] != lca[0], lca


def static_object_under_ego_motion():
    """A static car (global voxel centres) seen while the ego drives 3 m per frame and turns 90 deg
    in frame 2: in the grid it jumps by 3 voxels per frame (no overlap without compensation)."""
    points = np.stack(
        np.meshgrid(np.arange(3) + 0.5, np.arange(2) + 2.5, [0.5, 1.5], indexing='ij'), -1
    ).reshape(-1, 3)
    poses = [pose(0, 0), pose(3, 0), pose(6, 0, 1), pose(6, 3, 1), pose(6, 6, 1)]
    for t, p in enumerate(poses):
        mask = global_block_mask(points, p)
        assert mask.sum() == len(points)  # stays inside the grid
        yield frame([mask], [CAR], p, start=t == 0, embeddings=embed(0, t)[None])


@pytest.mark.parametrize('name', ALL)
def test_static_object_under_ego_motion_keeps_its_id(name):
    assoc = build(name)
    ids = ids_over(assoc, static_object_under_ego_motion())
    if assoc.compensates_ego_motion:
        assert len(set(ids)) == 1, ids
    if name in ('LaGSMinVISAssociator', 'LaGSCTVISAssociator'):
        assert len(set(ids)) == 1, ids  # embeddings do not depend on the pose


def test_ab3dmot_fits_the_same_global_box_whatever_the_ego_pose():
    assoc = build('LaGSAB3DMOTAssociator')
    boxes = np.concatenate([assoc.fit_boxes(f) for f in static_object_under_ego_motion()])
    np.testing.assert_allclose(boxes - boxes[:1], 0.0, atol=1e-9)
    np.testing.assert_allclose(boxes[0], [1.5, 3.0, 1.0, 3.0, 2.0, 2.0, 0.0], atol=1e-9)


def test_lca_without_ego_compensation_loses_the_static_object():
    ids = ids_over(build('LaGSLCAAssociator', compensate_ego_motion=False), static_object_under_ego_motion())
    assert len(set(ids)) == len(ids), ids


def test_a_class_change_never_joins_two_tracks_lca():
    mask = box_mask(4, 7, 4, 7)
    frames = [
        frame([mask], [CAR], pose(), start=True),
        frame([mask], [PEDESTRIAN], pose()),
        frame([mask], [PEDESTRIAN], pose()),
    ]
    ids = ids_over(build('LaGSLCAAssociator'), frames)
    assert ids[0] != ids[1] and ids[1] == ids[2], ids
    ab = ids_over(build('LaGSAB3DMOTAssociator'), frames)
    assert ab[0] != ab[1], ab


def test_sequence_start_drops_tracks():
    mask = box_mask(4, 7, 4, 7)
    assoc = build('LaGSLCAAssociator')
    a = assoc.associate(frame([mask], [CAR], pose(), start=True))
    b = assoc.associate(frame([mask], [CAR], pose(), start=True))
    assert a[0] != b[0]


def test_minvis_threshold_and_ctvis_memory_bank():
    mask = box_mask(4, 7, 4, 7)
    e0, e1 = np.array([[1.0, 0.0]]), np.array([[0.8, 0.6]])  # cosine 0.8 < 0.85
    minvis = build('LaGSMinVISAssociator')
    a = minvis.associate(frame([mask], [CAR], pose(), True, e0))
    b = minvis.associate(frame([mask], [CAR], pose(), False, e1))
    assert a[0] != b[0]
    loose = build('LaGSMinVISAssociator', sim_thr=0.75)
    assert (
        loose.associate(frame([mask], [CAR], pose(), True, e0))[0]
        == loose.associate(frame([mask], [CAR], pose(), False, e1))[0]
    )
    ctvis = build('LaGSCTVISAssociator', momentum=0.5, sim_thr=0.5)
    tid = ctvis.associate(frame([mask], [CAR], pose(), True, e0))[0]
    ctvis.associate(frame([mask], [CAR], pose(), False, e1))
    np.testing.assert_allclose(ctvis.tracks[int(tid)]['embed'], 0.5 * e0[0] + 0.5 * e1[0])
    # a track unseen for a frame is still in the bank (max_age 5), MinVIS's is gone (max_age 1)
    ctvis.associate(frame([], [], pose(), False, np.zeros((0, 2))))
    assert int(tid) in ctvis.tracks
    minvis.associate(frame([], [], pose(), False, np.zeros((0, 2))))
    assert not minvis.tracks


def test_embedding_methods_need_embeddings():
    with pytest.raises(ValueError, match='embeddings'):
        build('LaGSMinVISAssociator').associate(frame([box_mask(0, 2, 0, 2)], [CAR], pose(), True))


def test_bad_input_is_named():
    with pytest.raises(ValueError, match='masks'):
        AssocFrame(masks=np.zeros((2, 2)), labels=[1], pose=np.eye(4))
    with pytest.raises(ValueError, match='labels'):
        AssocFrame(masks=np.zeros((1, *SHAPE)), labels=[1, 2], pose=np.eye(4))
    with pytest.raises(ValueError, match='pose'):
        AssocFrame(masks=np.zeros((1, *SHAPE)), labels=[1], pose=np.eye(3))
    with pytest.raises(ValueError, match='grid'):
        build('LaGSLCAAssociator').associate(
            AssocFrame(masks=np.zeros((1, 2, 2, 2)), labels=[1], pose=np.eye(4))
        )
    with pytest.raises(ValueError, match='iou_thr'):
        build('LaGSLCAAssociator', iou_thr=0.0)
    with pytest.raises(ValueError, match='momentum'):
        build('LaGSCTVISAssociator', momentum=1.0)
    with pytest.raises(ValueError, match='min_hits'):
        build('LaGSAB3DMOTAssociator', min_hits=0)


def test_ab3dmot_min_hits_holds_back_new_tracks():
    assoc = build('LaGSAB3DMOTAssociator', min_hits=3)
    ids = []
    for t in range(5):
        masks = [box_mask(2, 5, 2, 5)] + ([box_mask(9, 12, 9, 12)] if t >= 3 else [])
        ids.append(assoc.associate(frame(masks, [CAR] * len(masks), pose(), start=t == 0)).tolist())
    assert all(i[0] == ids[0][0] > 0 for i in ids)  # reported from the first frames
    assert ids[3][1] == 0 and ids[4][1] == 0  # the late track has 1, 2 hits < 3: not reported yet


# ---------------------------------------------------------------- parts
def test_match_respects_the_gate_and_maximises():
    cost = np.array([[0.0, 1.0], [0.5, 0.1]])
    assert match(cost, np.ones_like(cost, bool)) == [(0, 0), (1, 1)]
    assert match(cost, np.array([[False, True], [False, False]])) == [(0, 1)]
    assert match(np.zeros((0, 3)), np.zeros((0, 3), bool)) == []


def test_cosine_similarity():
    np.testing.assert_allclose(
        cosine_similarity(np.array([[1.0, 0.0]]), np.array([[3.0, 4.0], [0.0, 2.0]])), [[0.6, 0.0]]
    )


def test_fit_box_recovers_a_rotated_rectangle():
    yaw = 0.4
    c, s = np.cos(yaw), np.sin(yaw)
    u, v = np.meshgrid(np.linspace(-2, 2, 21), np.linspace(-0.5, 0.5, 6), indexing='ij')
    xy = np.stack([u.ravel() * c - v.ravel() * s, u.ravel() * s + v.ravel() * c], 1) + [10.0, -3.0]
    points = np.concatenate([xy, np.full((len(xy), 1), 1.0)], 1)
    box = fit_box(points, np.array([0.2, 0.2, 0.5]))
    np.testing.assert_allclose(box, [10.0, -3.0, 1.0, 4.2, 1.2, 0.5, yaw], atol=1e-6)


def test_box_iou_and_giou_by_hand():
    a = np.array([[0.0, 0.0, 0.0, 3.0, 2.0, 1.0, 0.0]])
    b = a + [0.5, 0, 0, 0, 0, 0, 0]
    far = a + [5.0, 0, 0, 0, 0, 0, 0]
    np.testing.assert_allclose(box_iou_3d(a, b), [[5 / 7]], rtol=1e-5)  # 2.5*2 / (12 - 5)
    np.testing.assert_allclose(box_iou_3d(a, far, giou=True), [[-0.25]], rtol=1e-5)  # 0 - (16 - 12) / 16
    np.testing.assert_allclose(box_iou_3d(a, b, giou=True), [[5 / 7 - (7 - 7) / 7]], rtol=1e-5)


def test_kalman_learns_a_constant_velocity():
    kf = ConstantVelocityKalman(np.array([0.0, 0, 0, 4, 2, 1, 0]), 10.0, 1e4, 1.0, 0.01, 1.0)
    for t in range(1, 8):
        kf.predict()
        kf.update(np.array([2.0 * t, 0, 0, 4, 2, 1, 0]))
    kf.predict()
    assert abs(kf.box[0] - 16.0) < 0.5 and abs(kf.x[7] - 2.0) < 0.2


def test_kalman_orientation_correction_takes_the_nearer_yaw():
    kf = ConstantVelocityKalman(np.array([0.0, 0, 0, 4, 2, 1, 0.1]), 10.0, 1e4, 1.0, 0.01, 1.0)
    kf.predict()
    kf.update(np.array([0.0, 0, 0, 4, 2, 1, 0.1 + np.pi]))  # the same box turned by pi
    assert abs(kf.box[6] - 0.1) < 1e-6


def test_mask_iou_and_warp():
    a, b = box_mask(0, 2, 0, 2, 0, 1), box_mask(1, 3, 0, 2, 0, 1)
    np.testing.assert_allclose(mask_iou(a[None], np.stack([a, b])), [[1.0, 1 / 3]])
    grid = GridSpec.coerce(GRID)
    shift = np.eye(4)
    shift[0, 3] = 1.0  # one voxel along +x
    np.testing.assert_array_equal(warp_masks(a[None], grid, shift)[0], b)


def test_instances_from_panoptic_and_relabel():
    sem = np.full(SHAPE, 17)
    inst = np.zeros(SHAPE, np.int64)
    inst[box_mask(0, 2, 0, 2)] = 5
    sem[box_mask(0, 2, 0, 2)] = CAR
    inst[box_mask(5, 7, 5, 7)] = 9
    sem[box_mask(5, 7, 5, 7)] = PEDESTRIAN
    f, values = instances_from_panoptic(sem, inst, np.eye(4), True, embeddings={5: [1.0], 9: [2.0]})
    assert values.tolist() == [5, 9] and f.labels.tolist() == [CAR, PEDESTRIAN] and f.sequence_start
    np.testing.assert_array_equal(f.masks[1], inst == 9)
    assert f.embeddings.tolist() == [[1.0], [2.0]]
    out = relabel(inst, values, np.array([3, 0]))
    assert set(np.unique(out).tolist()) == {0, 3} and (out[inst == 5] == 3).all()
    with pytest.raises(KeyError, match='9'):
        instances_from_panoptic(sem, inst, np.eye(4), True, embeddings={5: [1.0]})


def test_registered_types():
    for name, cls in zip(
        ALL,
        (
            LaGSPerFrameAssociator,
            LaGSMinVISAssociator,
            LaGSCTVISAssociator,
            LaGSLCAAssociator,
            LaGSAB3DMOTAssociator,
        ),
    ):
        assert type(build(name)) is cls


def test_ab3dmot_keeps_two_crossing_objects_apart_through_the_crossing():
    """A drives +x, B drives +y; their paths cross in frame 6, where B is hidden behind A (a voxel
    belongs to one instance only: where they touch, A keeps it)."""
    assoc = build('LaGSAB3DMOTAssociator', max_age=2)
    seen: dict[str, set] = {'A': set(), 'B': set()}
    for t in range(10):
        a = box_mask(1 + t, 3 + t, 7, 9)
        b = box_mask(7, 9, 1 + t, 3 + t) & ~a
        masks, names = ([a], ['A']) if t == 6 else ([b, a], ['B', 'A'])
        ids = assoc.associate(frame(masks, [CAR] * len(masks), pose(), start=t == 0))
        for name, tid in zip(names, ids.tolist()):
            seen[name].add(tid)
    assert len(seen['A']) == 1 and len(seen['B']) == 1 and seen['A'] != seen['B'], seen
