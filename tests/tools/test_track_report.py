"""``tools/analysis/track_report.py`` on a hand-made world whose numbers are counted by hand:
two scenes (4 and 3 frames), a car and a pedestrian track in scene A, a car track in scene B, and
a car outside the camera mask that must not count."""

from __future__ import annotations

import importlib.util
import json
import math
import os.path as osp

import mmengine
import numpy as np
import pytest

from lags.datasets.occ3d_classes import OCC3D_NUSCENES_CLASSES
from lags.evaluation.functional import PredictionFileError, prediction_path, save_prediction
from tests.conftest import PYTHON, REPO_ROOT, run_cli


def _tool():
    path = osp.join(REPO_ROOT, 'tools', 'analysis', 'track_report.py')
    spec = importlib.util.spec_from_file_location('_tool_track_report', path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


track_report = _tool()

SHAPE = (10, 6, 2)
CAR, PED = OCC3D_NUSCENES_CLASSES.index('car'), OCC3D_NUSCENES_CLASSES.index('pedestrian')
ROAD, FREE = OCC3D_NUSCENES_CLASSES.index('driveable_surface'), OCC3D_NUSCENES_CLASSES.index('free')
SCENES = {'A': 4, 'B': 3}
#: Boxes (x, y slices at z = 1) of the GT tracks: (scene, GT id) -> (class, box).
CAR_BOX, PED_BOX = (slice(0, 2), slice(0, 2)), (slice(4, 5), slice(0, 2))  # 4 and 2 voxels
HIDDEN_BOX = (slice(9, 10), slice(0, 2))  # outside the camera mask
EMPTY_BOX = (slice(6, 8), slice(4, 5))  # free space (a false positive there is a car in scene A t1)
GT_TRACKS = {('A', 1): (CAR, CAR_BOX), ('A', 2): (PED, PED_BOX), ('B', 3): (CAR, CAR_BOX)}


def _gt(scene: str):
    sem = np.full(SHAPE, FREE, np.uint8)
    sem[:, :, 0] = ROAD
    inst = np.zeros(SHAPE, np.int32)
    for (s, gid), (cls, box) in GT_TRACKS.items():
        if s == scene:
            sem[(*box, 1)], inst[(*box, 1)] = cls, gid
    sem[(*HIDDEN_BOX, 1)], inst[(*HIDDEN_BOX, 1)] = CAR, 5
    mask = np.ones(SHAPE, np.uint8)
    mask[9] = 0
    return sem, inst, mask


def _perfect(scene, t, sem, inst):
    return sem, inst


def _per_frame(scene, t, sem, inst):
    """The perfect masks with new ids in every frame (never an id of an earlier frame)."""
    out = np.where(inst > 0, 100 * (t + 1) + inst, 0)
    return sem, out


def _flawed(scene, t, sem, inst):
    """Scene A: the car is id 7 in frames 0-1, a 1-of-4-voxel mask in frame 2 (IoU 0.25), id 8 in
    frame 3 (one switch, one fragment); the pedestrian id 9 throughout; a false positive car (id 20)
    in free space in frame 1. Scene B: its car is id 9 (ids are per scene: fresh in its frame 0)."""
    sem, out = sem.copy(), np.zeros_like(inst)
    out[inst == 5] = 30  # the hidden car, predicted but outside the region
    if scene == 'A':
        car = inst == 1
        if t in (0, 1):
            out[car] = 7
        elif t == 2:
            out[0, 0, 1] = 7
        else:
            out[car] = 8
        out[inst == 2] = 9
        if t == 1:
            sem[(*EMPTY_BOX, 1)], out[(*EMPTY_BOX, 1)] = CAR, 20
    else:
        out[inst == 3] = 9
    return sem, out


METHODS = dict(perfect=_perfect, per_frame=_per_frame, flawed=_flawed)


@pytest.fixture(scope='module')
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp('track_report')
    infos = []
    for scene, num_frames in SCENES.items():
        sem, inst, mask = _gt(scene)
        for t in range(num_frames):
            token = f'{scene}{t}'
            occ = root / 'occ' / token / 'labels.npz'
            occ.parent.mkdir(parents=True)
            np.savez(occ, semantics=sem, instances=inst, mask_camera=mask)
            for name, method in METHODS.items():
                ps, pi = method(scene, t, sem, inst)
                for layout in ('ours', 'official'):
                    save_prediction(
                        prediction_path(root / f'{name}_{layout}', scene, token), ps, pi, layout=layout
                    )
            infos.append(dict(token=token, scene_token=scene, frame_idx=t, occ_path=f'occ/{token}'))
    mmengine.dump(dict(metainfo=dict(version='test'), data_list=infos[::-1]), root / 'infos.pkl')  # unsorted
    return root


def _report(world, layout):
    dirs = {name: world / f'{name}_{layout}' for name in METHODS}
    return track_report.report(dirs, world / 'infos.pkl', layout=layout)


def _assert_entry(actual: dict, expected: dict) -> None:
    assert set(expected) <= set(actual)
    for key, value in expected.items():
        if isinstance(value, float) and math.isnan(value):
            assert math.isnan(actual[key]), key
        else:
            assert actual[key] == pytest.approx(value, abs=1e-12), key


@pytest.mark.parametrize('layout', ['ours', 'official'])
def test_hand_counted_numbers(world, layout):
    results = _report(world, layout)
    perfect, per_frame, flawed = (results[n] for n in METHODS)
    nan = math.nan
    # 11 visible GT instance-frames (car 7, pedestrian 4); the hidden car never counts.
    for res in (perfect, per_frame):
        for row, n in (('all', 11), ('car', 7), ('pedestrian', 4)):
            _assert_entry(
                res['frames'][row],
                {
                    'num_gt': n,
                    'num_pred': n,
                    'recall@0.25': 1.0,
                    'precision@0.25': 1.0,
                    'recall@0.5': 1.0,
                    'precision@0.5': 1.0,
                },
            )
    _assert_entry(perfect['frames']['bus'], {'num_gt': 0, 'num_pred': 0, 'recall@0.5': nan})
    _assert_entry(
        flawed['frames']['all'],
        {
            'num_gt': 11,
            'num_pred': 12,
            'recall@0.25': 1.0,
            'precision@0.25': 11 / 12,
            'recall@0.5': 10 / 11,
            'precision@0.5': 10 / 12,
        },
    )
    _assert_entry(
        flawed['frames']['car'],
        {
            'num_gt': 7,
            'num_pred': 8,
            'recall@0.25': 1.0,
            'precision@0.25': 7 / 8,
            'recall@0.5': 6 / 7,
            'precision@0.5': 6 / 8,
        },
    )
    _assert_entry(
        flawed['frames']['pedestrian'], {'num_gt': 4, 'num_pred': 4, 'recall@0.5': 1.0, 'precision@0.5': 1.0}
    )

    # GT tracks: 3 visible ones (frames 4, 4, 3).
    _assert_entry(
        perfect['tracks']['all'],
        {'num_tracks': 3, 'matched_fraction_mean': 1.0, 'id_switches_total': 0, 'fragments_total': 0},
    )
    # new ids every frame: frames - 1 switches per track (3, 3, 2), no fragment
    _assert_entry(
        per_frame['tracks']['all'],
        {
            'num_tracks': 3,
            'matched_fraction_mean': 1.0,
            'id_switches_total': 8,
            'id_switches_mean': 8 / 3,
            'id_switches_median': 3.0,
            'fragments_total': 0,
        },
    )
    _assert_entry(
        per_frame['tracks']['car'], {'num_tracks': 2, 'id_switches_total': 5, 'id_switches_median': 2.5}
    )
    # the flawed car of scene A: matched 7, 7, -, 8 -> 3/4 matched, 1 switch, 1 fragment
    _assert_entry(
        flawed['tracks']['all'],
        {
            'num_tracks': 3,
            'matched_fraction_mean': (0.75 + 1 + 1) / 3,
            'matched_fraction_median': 1.0,
            'id_switches_total': 1,
            'id_switches_mean': 1 / 3,
            'id_switches_median': 0.0,
            'fragments_total': 1,
            'fragments_mean': 1 / 3,
            'fragments_median': 0.0,
        },
    )
    _assert_entry(
        flawed['tracks']['car'],
        {'num_tracks': 2, 'matched_fraction_mean': 0.875, 'id_switches_total': 1, 'fragments_median': 0.5},
    )
    _assert_entry(
        flawed['tracks']['pedestrian'],
        {'num_tracks': 1, 'matched_fraction_mean': 1.0, 'id_switches_total': 0},
    )

    # tracked vs fresh predicted instances (ids seen in an earlier frame of the same scene)
    _assert_entry(
        perfect['queries']['all'],
        {'tracked_num': 8, 'tracked_mean_best_iou': 1.0, 'fresh_num': 3, 'fresh_precision@0.5': 1.0},
    )
    _assert_entry(
        per_frame['queries']['all'],
        {
            'tracked_num': 0,
            'tracked_mean_best_iou': nan,
            'tracked_precision@0.5': nan,
            'fresh_num': 11,
            'fresh_mean_best_iou': 1.0,
        },
    )
    # tracked: A1 7 (1), A1 9 (1), A2 7 (0.25), A2 9, A3 9, B1 9, B2 9
    # fresh: A0 7, A0 9, A1 20 (IoU 0), A3 8, B0 9
    _assert_entry(
        flawed['queries']['all'],
        {
            'tracked_num': 7,
            'tracked_mean_best_iou': 6.25 / 7,
            'tracked_precision@0.5': 6 / 7,
            'fresh_num': 5,
            'fresh_mean_best_iou': 0.8,
            'fresh_precision@0.5': 0.8,
        },
    )
    _assert_entry(
        flawed['queries']['pedestrian'], {'tracked_num': 3, 'fresh_num': 1, 'tracked_precision@0.5': 1.0}
    )


def test_both_layouts_give_the_same_report(world):
    ours, official = _report(world, 'ours'), _report(world, 'official')
    assert json.dumps(track_report._json_safe(ours), sort_keys=True) == json.dumps(
        track_report._json_safe(official), sort_keys=True
    )


def test_matching_is_one_to_one_hungarian_and_stats_follow_mot():
    # greedy by IoU would take only (0, 0) = 0.6; the assignment of largest total IoU keeps two pairs
    iou = np.array([[0.6, 0.45], [0.5, 0.0]])
    assert sorted(track_report.match(iou, 0.25)) == [(0, 1), (1, 0)]
    assert track_report.match(iou, 0.5) == [(0, 0)]
    assert track_report.match(np.zeros((0, 3)), 0.5) == []
    # switches compare with the last matched id across gaps; a fragment is a gap between matches
    assert track_report.track_stats([None, 4, 4, None, None, 4, 5, None]) == (4 / 8, 1, 1)
    assert track_report.track_stats([None, None]) == (0.0, 0, 0)


def test_cli_tables_and_json(world, tmp_path):
    out = tmp_path / 'report.json'
    proc = run_cli(
        [
            PYTHON,
            'tools/analysis/track_report.py',
            f'Perfect={world / "perfect_official"}',
            f'Per-Frame={world / "per_frame_official"}',
            '--ann-file',
            str(world / 'infos.pkl'),
            '--layout',
            'official',
            '--out-json',
            str(out),
        ]
    )
    lines = proc.stdout.splitlines()
    assert any(line.split() == ['all', 'id_switches_total', '0', '8'] for line in lines), proc.stdout
    assert any(line.split() == ['car', 'recall@0.5', '1.000', '1.000'] for line in lines)
    assert not any(line.startswith('bus ') for line in lines)  # empty class rows are left out
    saved = json.loads(out.read_text())
    assert saved['Per-Frame']['queries']['all']['tracked_mean_best_iou'] is None  # NaN as null
    assert saved['Perfect']['tracks']['all']['num_tracks'] == 3


def test_bad_input_is_named(world, tmp_path):
    with pytest.raises(PredictionFileError, match=r"records its 'layout' as 'XYZ'.*layout 'official'"):
        track_report.report({'x': world / 'perfect_ours'}, world / 'infos.pkl', layout='official')
    with pytest.raises(PredictionFileError, match=r'7 of 7 prediction files are missing: .*nothing'):
        track_report.report({'x': tmp_path / 'nothing'}, world / 'infos.pkl', layout='ours')
    with pytest.raises(FileNotFoundError, match=r'info file .*absent\.pkl is missing'):
        track_report.report({'x': world / 'perfect_ours'}, tmp_path / 'absent.pkl', layout='ours')
    with pytest.raises(SystemExit):
        track_report.main(['no-equals-sign', '--ann-file', str(world / 'infos.pkl'), '--layout', 'ours'])


def test_an_id_seen_outside_the_region_makes_a_later_instance_tracked():
    shape, keep = (4, 1, 1), np.array([True, True, False, False]).reshape(4, 1, 1)
    gt_sem = np.full(shape, CAR, np.uint8)
    gt_inst = np.array([1, 1, 0, 0]).reshape(shape)
    rep = track_report.TrackReport(OCC3D_NUSCENES_CLASSES, range(1, 11))
    for t, ids in enumerate(([0, 0, 3, 3], [3, 3, 0, 0])):  # id 3 hidden in frame 0, visible in 1
        pred_inst = np.array(ids).reshape(shape)
        inst = track_report.frame_instances(
            gt_sem, gt_inst, gt_sem, pred_inst, keep, len(OCC3D_NUSCENES_CLASSES)
        )
        rep.add('s', t, inst, pred_inst)
    queries = rep.compute()['queries']['all']
    assert (queries['tracked_num'], queries['fresh_num']) == (1, 0)
    with pytest.raises(ValueError, match="scene 's': frame 1 added after frame 1"):
        rep.add('s', 1, inst, pred_inst)
