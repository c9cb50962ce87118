"""``tools/track_offline.py`` + ``tools/eval_predictions.py`` on perfect masks with ids shuffled in
every frame (issue 13), and the official-layout writer's round trip."""

from __future__ import annotations

import importlib.util
import json
import os.path as osp

import mmengine
import numpy as np
import pytest

from lags.evaluation.functional import load_prediction, prediction_path
from lags.evaluation.functional.prediction_io import save_prediction, to_official_ids
from tests.conftest import PYTHON, REPO_ROOT, run_cli


def _tool(name: str):
    """A tool script as a module (in-process runs keep the tests fast; one test runs the CLI)."""
    spec = importlib.util.spec_from_file_location(f'_tool_{name}', osp.join(REPO_ROOT, 'tools', f'{name}.py'))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


track_offline, eval_predictions = _tool('track_offline'), _tool('eval_predictions')

SHAPE = (16, 16, 4)
FREE, ROAD, CAR = 17, 11, 4
NUM_FRAMES = 5
EGO_STEP = 2.0  # metres per frame along x: the static car moves 2 voxels per frame in the grid


def _world(scene: int, t: int):
    """GT of frame t: a static car (global), a slow car (+1 m per frame in the global frame), ego
    driving +x; ids 1 and 2 (10 + in scene 1)."""
    ego_x = EGO_STEP * t
    sem = np.full(SHAPE, FREE, np.uint8)
    sem[:, :, 0] = ROAD
    inst = np.zeros(SHAPE, np.int32)
    # voxel index i covers [i - 8, i - 7) m in the grid; global x = grid x + ego_x
    static_x0 = 10 - int(ego_x)  # global [2, 5) m
    slow_x0 = 2 + t - int(ego_x) + 4  # global [-2 + t, 1 + t) m
    for gid, x0, y0 in ((1, static_x0, 2), (2, slow_x0, 9)):
        sl = (slice(max(x0, 0), max(x0 + 3, 0)), slice(y0, y0 + 3), slice(1, 3))
        sem[sl], inst[sl] = CAR, gid + 10 * scene
    return sem, inst


@pytest.fixture(scope='module')
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp('track_offline')
    infos, rng = [], np.random.default_rng(0)
    for scene in range(2):
        for t in range(NUM_FRAMES):
            token = f's{scene}f{t}'
            sem, inst = _world(scene, t)
            occ = root / 'occ' / token / 'labels.npz'
            occ.parent.mkdir(parents=True)
            np.savez(occ, semantics=sem, instances=inst, mask_camera=np.ones(SHAPE, np.uint8))
            # perfect masks, ids shuffled in every frame
            ids = np.unique(inst[inst > 0])
            new = rng.permutation(100)[: len(ids)] + 1
            pred = np.zeros_like(inst)
            for a, b in zip(ids, new):
                pred[inst == a] = b
            save_prediction(prediction_path(root / 'pred', f'scene{scene}', token), sem, pred)
            ego = np.eye(4)
            ego[0, 3] = EGO_STEP * t
            infos.append(
                dict(
                    token=token,
                    scene_token=f'scene{scene}',
                    frame_idx=t,
                    occ_path=f'occ/{token}/labels.npz',
                    ego2global=ego.tolist(),
                    timestamp=float(t),
                )
            )
    meta = dict(occ_range=[-8.0, -8.0, 0.0, 8.0, 8.0, 4.0], voxel_size=[1.0, 1.0, 1.0], occ_frame='ego')
    mmengine.dump(dict(metainfo=meta, data_list=infos[::-1]), root / 'infos.pkl')  # unsorted on purpose
    return root


def _track_and_score(root, method: str, layout: str = 'ours', pred: str = 'pred') -> dict:
    out = root / f'{method}_{layout}'
    track_offline.main(
        [method, str(root / pred), str(out), '--ann-file', str(root / 'infos.pkl'), '--layout', layout]
    )
    return eval_predictions.main([str(out), '--layout', layout, '--ann-file', str(root / 'infos.pkl')])


def test_cli_runs_end_to_end(dataset):
    out, metrics = dataset / 'cli_lca', dataset / 'cli_lca.json'
    proc = run_cli(
        [
            PYTHON,
            'tools/track_offline.py',
            'lca',
            str(dataset / 'pred'),
            str(out),
            '--ann-file',
            str(dataset / 'infos.pkl'),
            '--layout',
            'ours',
        ]
    )
    assert 're-associated 10 frames' in proc.stdout
    run_cli(
        [
            PYTHON,
            'tools/eval_predictions.py',
            str(out),
            '--layout',
            'ours',
            '--ann-file',
            str(dataset / 'infos.pkl'),
            '--out',
            str(metrics),
        ]
    )
    assert json.loads(metrics.read_text())['AQ'] == pytest.approx(100.0)


@pytest.mark.parametrize('method', ['lca', 'ab3dmot'])
def test_trackers_recover_shuffled_ids(dataset, method):
    result = _track_and_score(dataset, method)
    assert result['AQ'] == pytest.approx(100.0) and result['STQ'] == pytest.approx(100.0)


def test_per_frame_does_not(dataset):
    result = _track_and_score(dataset, 'perframe')
    assert result['AQ'] < 50.0 and result['mIoU'] == pytest.approx(100.0)


def test_official_layout_in_and_out(dataset):
    # the same predictions in the official layout ([Z, Y, X], -1 = no instance, release id = ours - 1)
    infos = mmengine.load(dataset / 'infos.pkl')['data_list']
    for info in infos:
        sem, inst = load_prediction(
            prediction_path(dataset / 'pred', info['scene_token'], info['token']), layout='ours'
        )
        save_prediction(
            prediction_path(dataset / 'pred_official', info['scene_token'], info['token']),
            sem,
            inst,
            layout='official',
        )
    out = dataset / 'lca_official'
    track_offline.main(
        [
            'lca',
            str(dataset / 'pred_official'),
            str(out),
            '--ann-file',
            str(dataset / 'infos.pkl'),
            '--layout',
            'official',
        ]
    )
    # the same tracks as from the files in our layout (-1 kept where there is no instance)
    track_offline.main(
        ['lca', str(dataset / 'pred'), str(dataset / 'lca_ref'), '--ann-file', str(dataset / 'infos.pkl')]
    )
    for info in infos:
        _, got = load_prediction(
            prediction_path(out, info['scene_token'], info['token']), SHAPE, layout='official'
        )
        _, ref = load_prediction(
            prediction_path(dataset / 'lca_ref', info['scene_token'], info['token']), SHAPE, layout='ours'
        )
        np.testing.assert_array_equal(got, ref)  # the reader maps the release's -1 to our 0
    sem0, inst0 = load_prediction(prediction_path(out, 'scene0', 's0f0'), SHAPE, layout='official')
    assert inst0.min() == 0 and len(np.unique(inst0[inst0 > 0])) == 2
    with np.load(prediction_path(out, 'scene0', 's0f0')) as data:
        assert data['pano_sem'].shape == SHAPE[::-1] and 'layout' not in data.files
        assert data['pano_inst'].min() == -1  # -1 = no instance; the release's ids start at 0
        np.testing.assert_array_equal(data['pano_inst'], to_official_ids(inst0).transpose(2, 1, 0))


def test_official_writer_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    sem = rng.integers(0, 18, (3, 4, 5)).astype(np.uint8)
    inst = rng.integers(0, 4, (3, 4, 5)).astype(np.int32)  # ours: 0 = no instance
    path = tmp_path / 'a.npz'
    save_prediction(path, sem, inst, layout='official')
    with np.load(path) as data:
        np.testing.assert_array_equal(data['pano_sem'], sem.transpose(2, 1, 0))
    with np.load(path) as data:  # the release marks no instance with -1 and numbers tracks from 0
        np.testing.assert_array_equal(data['pano_inst'], np.where(inst == 0, -1, inst - 1).transpose(2, 1, 0))
    got_sem, got_inst = load_prediction(path, (3, 4, 5), layout='official')
    np.testing.assert_array_equal(got_sem, sem)
    np.testing.assert_array_equal(got_inst, inst)  # read back in ours
    with pytest.raises(ValueError, match='negative ids'):  # the writer takes our ids, never -1
        save_prediction(path, sem, inst - 1, layout='official')
    bad = tmp_path / 'bad.npz'
    np.savez(bad, pano_sem=sem.transpose(2, 1, 0), pano_inst=np.full((5, 4, 3), -2, np.int32))
    with pytest.raises(ValueError, match='below -1'):
        load_prediction(bad, (3, 4, 5), layout='official')
    with pytest.raises(ValueError, match='layout'):
        save_prediction(path, sem, inst, layout='zyx')


@pytest.mark.parametrize('layout', ['ours', 'official'])
def test_minvis_reads_embeddings_from_the_files(dataset, tmp_path, layout):
    """The embeddings stay keyed by the ids their voxels carry in both layouts (the release's
    ``obj_idxes`` count from 0 like its ``pano_inst``)."""
    root = tmp_path
    infos = mmengine.load(dataset / 'infos.pkl')['data_list']
    for info in infos:
        src = prediction_path(dataset / 'pred', info['scene_token'], info['token'])
        sem, inst = load_prediction(src, layout='ours')
        _, gt = _world(int(info['scene_token'][-1]), info['frame_idx'])
        ids = np.unique(inst[inst > 0])
        # the embedding of an instance is the one-hot of its hidden GT id
        embeds = np.stack([np.eye(32)[int(np.unique(gt[inst == i])[0])] for i in ids])
        dst = prediction_path(root / 'pred', info['scene_token'], info['token'])
        dst.parent.mkdir(parents=True, exist_ok=True)
        if layout == 'ours':
            np.savez(
                dst,
                pano_sem=sem,
                pano_inst=inst,
                layout=np.array('XYZ'),
                obj_idxes=ids,
                obj_embeddings=embeds,
            )
        else:  # the release's file: [Z, Y, X], -1 = none, ids (and obj_idxes) from 0
            np.savez(
                dst,
                pano_sem=sem.transpose(2, 1, 0),
                pano_inst=(inst.astype(np.int64) - 1).transpose(2, 1, 0),
                obj_idxes=ids.astype(np.int64) - 1,
                obj_embeddings=embeds,
            )
    mmengine.dump(mmengine.load(dataset / 'infos.pkl'), root / 'infos.pkl')
    for name in ('occ',):
        (root / name).symlink_to(dataset / name)
    result = _track_and_score(root, 'minvis', layout=layout)
    assert result['AQ'] == pytest.approx(100.0)
    # without embeddings MinVIS stops with the file named
    with pytest.raises(KeyError, match='obj_embeddings'):
        track_offline.main(
            ['minvis', str(dataset / 'pred'), str(root / 'x'), '--ann-file', str(dataset / 'infos.pkl')]
        )
