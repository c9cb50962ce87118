"""The GT instance rule (the release's ``BuildInstanceLabels``): ``assign_instance_ids``, its geometry
and the ``LaGSBuildInstanceLabels`` transform. The fixture-level parity is in
tests/parity/test_gt_instances.py."""

import glob
import os.path as osp
import pickle

import numpy as np
import pytest
import torch
from mmdet3d.registry import TRANSFORMS
from mmdet3d.structures import LiDARInstance3DBoxes

import lags  # noqa: F401  (registration)
from lags.datasets.converters import (
    assign_instance_ids,
    point_box_axis_relative_distance,
    point_box_distance,
    points_in_boxes,
    voxel_box_overlap,
)
from lags.datasets.converters.box_assignment import (
    REASON_NEAREST,
    REASON_NO_BOX_OF_CLASS,
    REASON_NOT_THING,
    REASON_ONE_OVERLAP,
    REASON_SEVERAL_OVERLAPS,
    REASON_TOO_FAR,
)
from lags.datasets.occ3d_classes import MMDET3D_NUSCENES_DET_CLASSES, OCC3D_NUSCENES_CLASSES

CAR, PED, ROAD = 4, 7, 11
# a 10 x 10 x 1 grid of 1 m voxels over [0, 10]^2 x [0, 1]: voxel (i, j, 0) spans [i, i + 1] x [j, j + 1]
GMIN, VS = [0.0, 0.0, 0.0], [1.0, 1.0, 1.0]


def _assign(sem, boxes, labels, ids, **kwargs):
    return assign_instance_ids(sem, np.array(boxes, float), labels, ids, range(1, 11), GMIN, VS, **kwargs)


def _aabb(x0, x1, y0, y1, z0=0.0, z1=1.0):
    """An axis-aligned box [x, y, z, l, w, h, 0] spanning the given intervals."""
    return [(x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2, x1 - x0, y1 - y0, z1 - z0, 0.0]


def test_inside_one_box_and_class_must_match():
    sem = np.full((10, 10, 1), 17)
    sem[2, 2, 0] = CAR
    sem[5, 5, 0] = ROAD  # stuff: never an id
    boxes = [[2.5, 2.5, 0.5, 2, 2, 2, 0.0], [2.5, 2.5, 0.5, 3, 3, 2, 0.0], [5.5, 5.5, 0.5, 2, 2, 2, 0]]
    out = _assign(sem, boxes, [CAR, PED, CAR], [7, 8, 9])
    assert out[2, 2, 0] == 7  # the pedestrian box contains it too, but is another class
    assert out[5, 5, 0] == 0 and (out > 0).sum() == 1
    assert out.dtype == np.int64


def test_voxel_cube_overlap_not_centre_and_touching_counts():
    """Voxel [4, 5]^2: A reaches into its corner (centre 0.64 m away), B stops 0.01 m short of its
    face (0.51 m away). The former rule (centre in no box -> nearest) gave B; the release gives A."""
    sem = np.full((10, 10, 1), 17)
    sem[4, 4, 0] = CAR
    a, b = _aabb(2.0, 4.05, 2.0, 4.05), _aabb(5.01, 7.0, 4.0, 5.0)
    out = _assign(sem, [a, b], [CAR, CAR], [1, 2], return_details=True)
    assert out['instance_ids'][4, 4, 0] == 1
    assert out['assign_reason'][4, 4, 0] == REASON_ONE_OVERLAP and out['overlap_count'][4, 4, 0] == 1
    # a face exactly on the voxel's face touches it: closed test
    touching = _aabb(5.0, 7.0, 4.0, 5.0)
    assert voxel_box_overlap([[4.0, 4.0, 0.0]], VS, np.array([touching]))[0, 0]
    assert not voxel_box_overlap([[4.0, 4.0, 0.0]], VS, np.array([b]))[0, 0]
    # and so does a box whose z range just reaches the voxel's bottom
    below = _aabb(4.0, 5.0, 4.0, 5.0, -1.0, 0.0)
    assert voxel_box_overlap([[4.0, 4.0, 0.0]], VS, np.array([below]))[0, 0]


def test_voxel_box_overlap_matches_polygon_intersection():
    shapely = pytest.importorskip('shapely')
    from shapely.geometry import Polygon, box

    rng = np.random.default_rng(3)
    boxes = np.c_[rng.uniform(-3, 3, (40, 3)), rng.uniform(0.2, 4, (40, 3)), rng.uniform(-np.pi, np.pi, 40)]
    vmin = rng.uniform(-5, 5, (300, 3))
    size = np.array([0.4, 0.5, 0.6])
    ours = voxel_box_overlap(vmin, size, boxes)
    ref = np.zeros_like(ours)
    for m, (x, y, z, length, width, h, yaw) in enumerate(boxes):
        c, s = np.cos(yaw), np.sin(yaw)
        local = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * [length / 2, width / 2]
        poly = Polygon(local @ np.array([[c, s], [-s, c]]) + [x, y])
        for n, v in enumerate(vmin):
            bev = box(v[0], v[1], v[0] + size[0], v[1] + size[1])
            ref[n, m] = poly.intersects(bev) and z - h / 2 <= v[2] + size[2] and z + h / 2 >= v[2]
    assert shapely.__version__ and ours.any() and not ours.all()
    np.testing.assert_array_equal(ours, ref)


def test_several_overlaps_extent_scaled_distance_over_all_boxes():
    sem = np.full((10, 10, 1), 17)
    # the voxel [4, 5] x [4, 5] (centre 4.5, 4.5) overlaps A and B; its centre lies inside neither:
    # A (1 m wide in y) is 0.1 m away in x, scaled 0.1 x 2 (A's length) = 0.2; B (5 m long) is
    # 0.05 m away, scaled 0.05 x 5 = 0.25: the release picks A although B is nearer
    sem[4, 4, 0] = CAR
    a = _aabb(2.4, 4.4, 4.0, 5.0)
    b = _aabb(4.55, 9.55, 4.0, 5.0)
    out = _assign(sem, [a, b], [CAR, CAR], [1, 2], return_details=True)
    assert out['instance_ids'][4, 4, 0] == 1
    assert out['assign_reason'][4, 4, 0] == REASON_SEVERAL_OVERLAPS and out['overlap_count'][4, 4, 0] == 2
    np.testing.assert_allclose(out['assign_metric'][4, 4, 0], 0.2, rtol=1e-12)
    np.testing.assert_allclose(point_box_distance([[4.5, 4.5, 0.5]], np.array([a, b]))[0], [0.1, 0.05])
    np.testing.assert_allclose(
        point_box_axis_relative_distance([[4.5, 4.5, 0.5]], np.array([a, b]))[0], [0.2, 0.25]
    )
    # a third, tiny box that does not overlap the voxel but is nearer in scaled terms wins
    c = _aabb(5.1, 5.2, 4.45, 4.55)  # 0.6 m away in x, scaled by its 0.1 m length: 0.06
    assert not voxel_box_overlap([[4.0, 4.0, 0.0]], VS, np.array([c]))[0, 0]
    out = _assign(sem, [a, b, c], [CAR, CAR, CAR], [1, 2, 3], return_details=True)
    assert out['instance_ids'][4, 4, 0] == 3 and out['assigned_box_index'][4, 4, 0] == 2
    # a centre inside a box always wins (distance 0); ties (inside both) go to the first box
    sem[7, 7, 0] = CAR
    d, e = _aabb(6.0, 8.0, 6.0, 8.0), _aabb(7.2, 9.0, 7.2, 9.0)
    for order, first in (((d, e), 1), ((e, d), 1)):
        out = _assign(sem, list(order), [CAR, CAR], [1, 2], return_details=True)
        assert out['instance_ids'][7, 7, 0] == first
        assert out['multi_overlap_tied_boxes'][7, 7, 0] == 2


def test_outside_all_boxes_nearest_box_within_max_distance_and_rotation():
    sem = np.full((10, 10, 1), 17)
    sem[0, 0, 0] = CAR  # (0.5, 0.5)
    sem[9, 0, 0] = CAR  # (9.5, 0.5)
    # box 1 rotated by 90 deg: long side along y, spans x in [2, 3], y in [0, 6]
    boxes = [[2.5, 3.0, 0.5, 6, 1, 1, np.pi / 2], [8.5, 8.5, 0.5, 1, 1, 1, 0.0]]
    out = _assign(sem, boxes, [CAR, CAR], [11, 12], return_details=True)
    assert out['instance_ids'][0, 0, 0] == 11  # 1.5 m from box 11, ~11 m from box 12
    np.testing.assert_allclose(point_box_distance([[0.5, 0.5, 0.5]], boxes)[0], [1.5, np.hypot(7.5, 7.5)])
    assert out['instance_ids'][9, 0, 0] == 11  # distance 6.5 to box 11 vs 7.5 to box 12
    assert out['assign_reason'][0, 0, 0] == REASON_NEAREST and out['overlap_count'][0, 0, 0] == 0
    np.testing.assert_allclose(out['assign_metric'][0, 0, 0], 1.5)
    # the cap is inclusive; beyond it: no instance
    capped = _assign(sem, boxes, [CAR, CAR], [11, 12], max_distance=1.5, return_details=True)
    assert capped['instance_ids'][0, 0, 0] == 11 and capped['instance_ids'][9, 0, 0] == 0
    assert capped['assign_reason'][9, 0, 0] == REASON_TOO_FAR and capped['assigned_box_index'][9, 0, 0] == -1
    np.testing.assert_allclose(capped['assign_metric'][9, 0, 0], 6.5)


def test_class_without_box_gets_no_instance_and_bad_input():
    sem = np.full((10, 10, 1), 17)
    sem[1, 1, 0] = PED
    out = _assign(sem, [[1.5, 1.5, 0.5, 2, 2, 2, 0]], [CAR], [3], return_details=True)
    assert out['instance_ids'][1, 1, 0] == 0
    assert out['assign_reason'][1, 1, 0] == REASON_NO_BOX_OF_CLASS and out['overlap_count'][1, 1, 0] == 0
    assert out['assign_reason'][0, 0, 0] == REASON_NOT_THING and out['overlap_count'][0, 0, 0] == -1
    # the release's convention: -1 = none, id 0 valid
    rel = _assign(sem, [[1.5, 1.5, 0.5, 2, 2, 2, 0]], [PED], [0], no_instance_id=-1)
    assert rel[1, 1, 0] == 0 and rel[0, 0, 0] == -1
    with pytest.raises(ValueError, match='must differ from no_instance_id=0'):
        _assign(sem, [[1.5, 1.5, 0.5, 2, 2, 2, 0]], [CAR], [0])
    with pytest.raises(ValueError, match=r'\(M, 7\)'):
        points_in_boxes(np.zeros((1, 3)), np.zeros((2, 5)))
    with pytest.raises(ValueError, match='max_distance'):
        _assign(sem, [[1.5, 1.5, 0.5, 2, 2, 2, 0]], [CAR], [3], max_distance=-1.0)
    with pytest.raises(ValueError, match='NaN or inf'):
        _assign(sem, [[np.nan, 1.5, 0.5, 2, 2, 2, 0]], [CAR], [3])


def _transform_results(sem, boxes_gravity, labels, ids, frame='lidar'):
    bottom = np.array(boxes_gravity, dtype=np.float32)
    bottom[:, 2] -= bottom[:, 5] / 2
    return dict(
        gt_pano_sem=sem,
        gt_pano_inst=np.zeros(sem.shape, dtype=np.int64),
        grid_frame=frame,
        occ_range=[*GMIN, 10.0, 10.0, 1.0],
        voxel_size=VS,
        ann_info=dict(
            gt_bboxes_3d=LiDARInstance3DBoxes(torch.from_numpy(bottom), box_dim=7),
            gt_labels_3d=np.asarray(labels),
            instance_ids=np.asarray(ids),
        ),
    )


def test_transform_rebuilds_the_labels_from_mmdet3d_boxes():
    sem = np.full((10, 10, 1), 17)
    sem[4, 4, 0] = CAR
    sem[0, 0, 0] = CAR
    boxes = [_aabb(2.0, 4.05, 2.0, 4.05), _aabb(5.01, 7.0, 4.0, 5.0), [2.5, 3.0, 0.5, 6, 1, 1, np.pi / 2]]
    step = TRANSFORMS.build(
        dict(type='LaGSBuildInstanceLabels', thing_classes=range(1, 11), max_distance=100.0)
    )
    results = step(_transform_results(sem, boxes, [CAR] * 3, [5, 6, 7]))
    ref = assign_instance_ids(sem, np.array(boxes, np.float32), [CAR] * 3, [5, 6, 7], range(1, 11), GMIN, VS)
    np.testing.assert_array_equal(results['gt_pano_inst'], ref)
    assert results['gt_pano_inst'][4, 4, 0] == 5 and results['gt_pano_inst'][0, 0, 0] == 7
    # the cap comes from the config
    step = TRANSFORMS.build(
        dict(type='LaGSBuildInstanceLabels', thing_classes=range(1, 11), max_distance=0.1)
    )
    assert step(_transform_results(sem, boxes, [CAR] * 3, [5, 6, 7]))['gt_pano_inst'][0, 0, 0] == 0
    assert 'max_distance=0.1' in repr(step)


def test_transform_errors_name_what_is_missing():
    sem = np.full((10, 10, 1), 17)
    boxes = [_aabb(2.0, 4.0, 2.0, 4.0)]
    step = TRANSFORMS.build(dict(type='LaGSBuildInstanceLabels', thing_classes=range(1, 11)))
    results = _transform_results(sem, boxes, [CAR], [5])
    del results['grid_frame']
    with pytest.raises(KeyError, match='LaGSGridFrame'):
        step(results)
    results = _transform_results(sem[:9], boxes, [CAR], [5])
    with pytest.raises(ValueError, match=r'gt_pano_sem has shape \(9, 10, 1\)'):
        step(results)
    results = _transform_results(sem, boxes, [CAR], [5])
    del results['ann_info']
    with pytest.raises(KeyError, match='lacks its boxes'):
        step(results)
    with pytest.raises(ValueError, match='max_distance'):
        TRANSFORMS.build(dict(type='LaGSBuildInstanceLabels', thing_classes=[1], max_distance=-2))


def test_points_in_boxes_matches_devkit():
    from nuscenes.utils.data_classes import Box
    from nuscenes.utils.geometry_utils import points_in_box
    from pyquaternion import Quaternion

    rng = np.random.default_rng(0)
    boxes = np.c_[rng.uniform(-5, 5, (6, 3)), rng.uniform(0.5, 4, (6, 3)), rng.uniform(-np.pi, np.pi, 6)]
    pts = rng.uniform(-7, 7, (4000, 3))
    ours = points_in_boxes(pts, boxes)
    for m, b in enumerate(boxes):
        ref = points_in_box(Box(b[:3], [b[4], b[3], b[5]], Quaternion(axis=[0, 0, 1], angle=b[6])), pts.T)
        np.testing.assert_array_equal(ours[:, m], ref)
    assert ours.any()


@pytest.fixture
def demo(nuscenes_demo_dir):
    (pkl,) = glob.glob(osp.join(nuscenes_demo_dir, '*.pkl'))
    with open(pkl, 'rb') as f:
        info = pickle.load(f)['data_list'][0]
    pts = np.fromfile(osp.join(nuscenes_demo_dir, info['lidar_points']['lidar_path']), np.float32).reshape(
        -1, 5
    )
    return info, pts


def test_demo_boxes_are_gravity_centred_lidar_frame(demo):
    info, pts = demo
    boxes = np.array([i['bbox_3d'] for i in info['instances']])
    assert len(boxes) == 69
    counts = points_in_boxes(pts[:, :3], boxes).sum(0)
    ref = np.array([i['num_lidar_pts'] for i in info['instances']])
    # the devkit counted on the same sweep (the info's num_lidar_pts): close agreement, and far
    # closer than if z were the bottom centre
    err = np.abs(counts - ref).sum()
    shifted = boxes.copy()
    shifted[:, 2] += shifted[:, 5] / 2
    err_bottom = np.abs(points_in_boxes(pts[:, :3], shifted).sum(0) - ref).sum()
    assert err <= 0.05 * ref.sum() and err_bottom > 5 * err


def test_demo_ids_follow_the_release_rule(demo):
    """The real keyframe's 69 boxes: the vectorised rule against a per-voxel loop of the rule's cases,
    and the pipeline transform (mmdet3d boxes) against the function."""
    info, pts = demo
    boxes = np.array([i['bbox_3d'] for i in info['instances']])
    det = [MMDET3D_NUSCENES_DET_CLASSES[i['bbox_label_3d']] for i in info['instances']]
    labels = np.array([OCC3D_NUSCENES_CLASSES.index(c) for c in det])
    ids = np.arange(1, len(boxes) + 1)
    # voxels from the LiDAR points (0.4 m, the Occ3D grid), labelled with the class of a box
    # containing their point (points in no box: road)
    gmin, vs, shape = np.array([-40.0, -40.0, -1.0]), np.full(3, 0.4), (200, 200, 16)
    p = pts[:, :3].astype(np.float64)
    idx = np.floor((p - gmin) / vs).astype(int)
    ok = np.all((idx >= 0) & (idx < shape), axis=1)
    p, idx = p[ok], idx[ok]
    inside = points_in_boxes(p, boxes)
    sem = np.full(shape, 17, dtype=np.uint8)
    sem[idx[:, 0], idx[:, 1], idx[:, 2]] = 11
    has = inside.any(1)
    sem[idx[has, 0], idx[has, 1], idx[has, 2]] = labels[np.argmax(inside[has], axis=1)]
    out = assign_instance_ids(sem, boxes, labels, ids, range(1, 11), gmin, vs, return_details=True)
    thing = np.isin(sem, range(1, 11))
    np.testing.assert_array_equal(out['instance_ids'] > 0, thing)  # every box within 100 m
    # reference: the rule's cases voxel by voxel (float64 loop)
    vi = np.argwhere(thing)
    centres = gmin + (vi + 0.5) * vs
    overlap = voxel_box_overlap(gmin + vi * vs, vs, boxes)
    reasons = set()
    for r, v in enumerate(vi):
        same = np.nonzero(labels == sem[tuple(v)])[0]
        cands = same[overlap[r, same]]
        if len(cands) == 1:
            expect = cands[0]
        elif len(cands) == 0:
            expect = same[np.argmin(point_box_distance(centres[r : r + 1], boxes[same])[0])]
        else:
            expect = same[np.argmin(point_box_axis_relative_distance(centres[r : r + 1], boxes[same])[0])]
        assert out['instance_ids'][tuple(v)] == ids[expect]
        reasons.add(int(out['assign_reason'][tuple(v)]))
    assert {REASON_ONE_OVERLAP, REASON_SEVERAL_OVERLAPS} <= reasons
    assert len(np.unique(out['instance_ids'][thing])) > 20  # many of the 69 boxes got voxels
    # the transform on the pipeline's bottom-centred float32 boxes gives the same labels
    bottom = boxes.astype(np.float32)
    bottom[:, 2] -= bottom[:, 5] / 2
    step = TRANSFORMS.build(dict(type='LaGSBuildInstanceLabels', thing_classes=range(1, 11)))
    results = step(
        dict(
            gt_pano_sem=sem.astype(np.int64),
            grid_frame='lidar',
            occ_range=[*gmin, *(gmin + vs * shape)],
            voxel_size=vs,
            gt_bboxes_3d=LiDARInstance3DBoxes(torch.from_numpy(bottom), box_dim=7),
            gt_labels_3d=labels,
            gt_instance_ids=ids,
        )
    )
    f32 = assign_instance_ids(sem, boxes.astype(np.float32), labels, ids, range(1, 11), gmin, vs)
    np.testing.assert_array_equal(results['gt_pano_inst'], f32)
    # float32 (the release's dtype) and float64 agree but for a handful of boundary voxels
    assert (f32 != out['instance_ids']).sum() <= 0.001 * thing.sum()


@pytest.mark.parametrize('test_mode', [False, True])
def test_pipeline_rebuilds_the_synthetic_worlds_labels(tiny_world, test_mode):
    """The dataset's boxes (``ann_info`` in training, ``eval_ann_info`` in test mode) through
    ``LaGSGridFrame`` and ``LaGSBuildInstanceLabels``: the synthetic world paints an object's voxels
    where their centres lie inside its box, and its objects do not overlap, so the release's rule
    gives back the world's own ids."""
    from mmdet3d.registry import DATASETS

    split = 'val' if test_mode else 'train'
    pipeline = [
        dict(type='LaGSLoadMultiViewImages'),
        dict(type='LaGSLoadOccPanopticGT', grid_shape=(40, 40, 8)),
        dict(type='LaGSGridFrame', frame='lidar'),
        dict(type='LaGSBuildInstanceLabels', thing_classes=range(1, 11), max_distance=100.0),
    ]
    dataset = DATASETS.build(
        dict(
            type='Occ3DPanopticNuScenesDataset',
            data_root=tiny_world,
            ann_file=f'synthetic_infos_{split}.pkl',
            pipeline=[],
            test_mode=test_mode,
        )
    )
    steps = [TRANSFORMS.build(step) for step in pipeline]
    checked = 0
    for i in range(min(3, dataset.num_samples)):
        info = dataset.get_data_info(i)
        world = np.load(info['occ_path'])['instances']
        out = dict(info, box_type_3d=dataset.box_type_3d, box_mode_3d=dataset.box_mode_3d)
        for step in steps:
            out = step(out)
        np.testing.assert_array_equal(out['gt_pano_inst'], world)
        checked += int((world > 0).sum())
    assert checked > 0
