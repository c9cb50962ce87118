"""tools/eval_predictions.py and the prediction file format: scores a prediction folder like the
accumulator does, and stops on a missing or malformed file, naming it."""

from __future__ import annotations

import importlib.util
import io
import json
import os.path as osp
import re
import runpy
import sys

import mmengine
import numpy as np
import pytest
import torch

from lags.evaluation.functional import (
    PredictionFileError,
    load_prediction,
    prediction_path,
    save_prediction,
    stored_shape,
)

from ..conftest import REPO_ROOT
from .helpers import accumulate, assert_results_equal, random_frames


def _load_tool(name):
    spec = importlib.util.spec_from_file_location(name, osp.join(REPO_ROOT, 'tools', f'{name}.py'))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _npy_bytes(array):
    """The bytes of a .npy file (what np.save writes) holding ``array``."""
    buffer = io.BytesIO()
    np.save(buffer, array)
    return buffer.getvalue()


@pytest.fixture(scope='module')
def tool():
    return _load_tool('eval_predictions')


@pytest.fixture
def dataset(tmp_path):
    """An Occ3D-nuScenes-like split on disk: infos, GT labels.npz, and prediction files."""
    frames = random_frames(np.random.default_rng(0), num_classes=18)
    data_list = []
    pred_dir = tmp_path / 'preds'
    for seq, t, gs, gi, ps, pi, m in frames:
        token = f'{seq}-{t:02d}'
        occ_dir = tmp_path / 'data' / 'occ3d_panoptic' / seq / token
        occ_dir.mkdir(parents=True)
        np.savez(
            occ_dir / 'labels.npz',
            semantics=gs.astype(np.uint8),
            instances=gi,
            mask_camera=m.astype(np.uint8),
        )
        save_prediction(prediction_path(pred_dir, seq, token), ps.astype(np.uint8), pi)
        data_list.append(
            dict(token=token, scene_token=seq, frame_idx=t, occ_path=f'occ3d_panoptic/{seq}/{token}')
        )
    ann_file = tmp_path / 'data' / 'infos_val.pkl'
    mmengine.dump(dict(metainfo=dict(version='test'), data_list=data_list), str(ann_file))
    return frames, pred_dir, ann_file


def test_scores_like_the_accumulator_for_both_regions(tool, dataset, tmp_path):
    frames, pred_dir, ann_file = dataset
    results = tool.evaluate(pred_dir, ann_file, regions=('visible', 'occupied'), layout='ours')
    for region in ('visible', 'occupied'):
        expected = accumulate(frames, region=region).compute()
        for key, value in expected.items():
            np.testing.assert_allclose(results[region][key], value, rtol=1e-12, err_msg=f'{region} {key}')
    out = tmp_path / 'metrics.json'
    metrics = tool.main(
        [
            str(pred_dir),
            '--layout',
            'ours',
            '--ann-file',
            str(ann_file),
            '--region',
            'both',
            '--out',
            str(out),
        ]
    )
    assert metrics['AQ'] == pytest.approx(100 * results['visible']['AQ'])
    assert metrics['AQ_occupied'] == pytest.approx(100 * results['occupied']['AQ'])
    assert json.loads(out.read_text())['STQ'] == pytest.approx(metrics['STQ'])


def test_a_missing_prediction_file_is_an_error_naming_it(tool, dataset):
    frames, pred_dir, ann_file = dataset
    missing = prediction_path(pred_dir, 'scene-1', 'scene-1-02')
    missing.unlink()
    with pytest.raises(PredictionFileError, match=r'1 of 12 prediction files are missing: .*scene-1-02\.npz'):
        tool.evaluate(pred_dir, ann_file, layout='ours')


@pytest.mark.parametrize(
    'corrupt, match',
    [
        (lambda path: path.write_bytes(b'not a zip archive'), 'is not a readable .npz'),
        (lambda path: np.savez(path, pano_sem=np.zeros((6, 5, 4), np.uint8)), r"lacks \['pano_inst'\]"),
        (
            lambda path: np.savez(path, pano_sem=np.zeros((6, 5), np.uint8), pano_inst=np.zeros((6, 5), int)),
            r'pano_sem has shape \(6, 5\), expected \(6, 5, 4\)',
        ),
        (
            lambda path: np.savez(path, pano_sem=np.zeros((6, 5, 4)), pano_inst=np.zeros((6, 5, 4), int)),
            'pano_sem has dtype float64',
        ),
        (
            lambda path: np.savez(
                path, pano_sem=np.full((6, 5, 4), 40, np.uint8), pano_inst=np.zeros((6, 5, 4), int)
            ),
            'pred_sem has class 40',
        ),
        (lambda path: path.write_bytes(path.read_bytes()[:-40]), 'is not a readable .npz'),  # truncated
        (lambda path: path.write_bytes(_npy_bytes(np.zeros(3))), 'holds a single .npy array'),
    ],
)
def test_a_malformed_prediction_file_is_an_error_naming_it(tool, dataset, corrupt, match):
    frames, pred_dir, ann_file = dataset
    path = prediction_path(pred_dir, 'scene-2', 'scene-2-01')
    corrupt(path)
    with pytest.raises(PredictionFileError, match=match) as info:
        tool.evaluate(pred_dir, ann_file, layout='ours')
    assert str(path) in str(info.value)


def test_bad_infos_and_gt_are_named(tool, dataset, tmp_path):
    frames, pred_dir, ann_file = dataset
    infos = mmengine.load(str(ann_file))
    del infos['data_list'][3]['occ_path']
    broken = tmp_path / 'broken.pkl'
    mmengine.dump(infos, str(broken))
    with pytest.raises(KeyError, match=r"info 3 \(scene-0-03\) lacks \['occ_path'\]"):
        tool.evaluate(pred_dir, broken, data_root=tmp_path / 'data', layout='ours')
    with pytest.raises(FileNotFoundError, match='GT file .*labels.npz is missing'):
        tool.evaluate(pred_dir, ann_file, data_root=tmp_path, layout='ours')


def test_prediction_round_trip_keeps_values_and_dtypes(tmp_path):
    sem = torch.randint(0, 18, (4, 3, 2), dtype=torch.uint8)
    inst = torch.randint(0, 2**40, (4, 3, 2))
    path = prediction_path(tmp_path, 'scene-x', 'tok')
    assert path == tmp_path / 'scene-x' / 'tok.npz'
    save_prediction(path, sem, inst)
    loaded_sem, loaded_inst = load_prediction(path, (4, 3, 2), layout='ours')
    assert loaded_sem.dtype == np.uint8 and loaded_inst.dtype == np.int64
    np.testing.assert_array_equal(loaded_sem, sem.numpy())
    np.testing.assert_array_equal(loaded_inst, inst.numpy())
    with pytest.raises(PredictionFileError, match='missing'):
        load_prediction(tmp_path / 'nope.npz', layout='ours')
    with pytest.raises(ValueError, match='differ in shape'):
        save_prediction(path, sem, inst[:1])


# ---------------------------------------------------------------- no frame counted twice
def test_an_info_file_listing_a_frame_four_times_is_an_error_naming_frame_and_file(tool, dataset, tmp_path):
    frames, pred_dir, ann_file = dataset
    infos = mmengine.load(str(ann_file))
    infos['data_list'] += [dict(infos['data_list'][5]) for _ in range(3)]  # scene-1-01 four times
    repeated = tmp_path / 'data' / 'repeated.pkl'
    mmengine.dump(infos, str(repeated))
    with pytest.raises(
        tool.InputFileError,
        match=rf'info file {re.escape(str(repeated))} lists 1 frame\(s\) more than once.*'
        r"frame 1 \(token 'scene-1-01'\) of scene 'scene-1' 4 times \(infos \[5, 12, 13, 14\]\)",
    ):
        tool.evaluate(pred_dir, repeated, layout='ours')
    # One token at two positions, or two tokens at one position, is one frame listed twice too.
    for changed in (dict(frame_idx=9), dict(token='scene-1-99')):
        infos['data_list'] = infos['data_list'][:12] + [dict(infos['data_list'][5], **changed)]
        mmengine.dump(infos, str(repeated))
        with pytest.raises(tool.InputFileError, match=r"of scene 'scene-1' 2 times \(infos \[5, 12\]\)"):
            tool.evaluate(pred_dir, repeated, layout='ours')


def test_a_non_integer_frame_idx_is_named(tool, dataset, tmp_path):
    frames, pred_dir, ann_file = dataset
    infos = mmengine.load(str(ann_file))
    infos['data_list'][2]['frame_idx'] = '2'
    bad = tmp_path / 'data' / 'bad.pkl'
    mmengine.dump(infos, str(bad))
    with pytest.raises(tool.InputFileError, match=r"info 2 \(scene-0-02\) has frame_idx '2', not an integer"):
        tool.evaluate(pred_dir, bad, layout='ours')


# ---------------------------------------------------------------- unreadable info and GT files are named
def test_an_info_file_that_is_not_a_pickle_is_named(tool, dataset, tmp_path):
    frames, pred_dir, ann_file = dataset
    bad = tmp_path / 'infos_val.pkl'
    bad.write_bytes(b'this is not a pickle')
    with pytest.raises(tool.InputFileError, match=rf'info file {re.escape(str(bad))} cannot be read'):
        tool.evaluate(pred_dir, bad, layout='ours')
    with pytest.raises(FileNotFoundError, match=r'info file .*absent\.pkl is missing'):
        tool.evaluate(pred_dir, tmp_path / 'absent.pkl', layout='ours')
    mmengine.dump(42, str(bad))
    with pytest.raises(tool.InputFileError, match='expected a non-empty list of frame infos'):
        tool.evaluate(pred_dir, bad, layout='ours')


GRID = (6, 5, 4)


@pytest.mark.parametrize(
    'corrupt, error, match',
    [
        (
            lambda path: path.write_bytes(b'PK\x03\x04 not really'),
            'InputFileError',
            'is not a readable .npz file',
        ),
        (lambda path: path.write_bytes(path.read_bytes()[:-40]), 'InputFileError', 'is not a readable .npz'),
        (
            lambda path: np.savez(path, semantics=np.zeros(GRID, np.uint8), instances=np.zeros(GRID, int)),
            KeyError,
            r"lacks \['mask_camera'\]",
        ),
        (
            lambda path: np.savez(
                path,
                semantics=np.zeros((6, 5), np.uint8),
                instances=np.zeros((6, 5)),
                mask_camera=np.ones((6, 5)),
            ),
            'InputFileError',
            r'semantics has shape \(6, 5\), expected an \[X, Y, Z\] grid',
        ),
        (
            lambda path: np.savez(
                path,
                semantics=np.zeros(GRID, np.uint8),
                instances=np.zeros((6, 5, 3), int),
                mask_camera=np.ones(GRID, np.uint8),
            ),
            'InputFileError',
            r'instances has shape \(6, 5, 3\), expected an \[X, Y, Z\] grid of the semantics '
            r'shape \(6, 5, 4\)',
        ),
        (
            lambda path: np.savez(
                path,
                semantics=np.zeros(GRID),
                instances=np.zeros(GRID, int),
                mask_camera=np.ones(GRID, np.uint8),
            ),
            'InputFileError',
            'semantics has dtype float64',
        ),
    ],
)
def test_a_bad_gt_file_is_an_error_naming_it(tool, dataset, tmp_path, corrupt, error, match):
    frames, pred_dir, ann_file = dataset
    path = tmp_path / 'data' / 'occ3d_panoptic' / 'scene-2' / 'scene-2-01' / 'labels.npz'
    corrupt(path)
    error = getattr(tool, error) if isinstance(error, str) else error
    with pytest.raises(error, match=match) as info:
        tool.evaluate(pred_dir, ann_file, layout='ours')
    assert str(path) in str(info.value)


# ---------------------------------------------------------------- the stated layout
def _write_plain(path, sem, inst):
    """A prediction file without the layout marker (as the authors' release writes them)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, pano_sem=sem, pano_inst=inst)


def test_official_layout_files_score_like_ours_and_a_wrong_layout_is_named(tool, dataset, tmp_path):
    frames, pred_dir, ann_file = dataset
    official, unmarked = tmp_path / 'official', tmp_path / 'unmarked'
    for seq, t, _, _, ps, pi, _ in frames:
        token = f'{seq}-{t:02d}'
        # the release's files: [Z, Y, X], -1 = no instance, ids from 0 (our id k is its k - 1)
        release_inst = np.where(pi == 0, -1, pi - 1).astype(np.int64).T
        _write_plain(
            prediction_path(official, seq, token), ps.astype(np.uint8).transpose(2, 1, 0), release_inst
        )
        _write_plain(prediction_path(unmarked, seq, token), ps.astype(np.uint8), pi)
    ours = tool.evaluate(pred_dir, ann_file, layout='ours')['visible']
    assert_results_equal(tool.evaluate(official, ann_file, layout='official')['visible'], ours)
    assert_results_equal(tool.evaluate(unmarked, ann_file, layout='ours')['visible'], ours)
    # The release's files read as ours, and unmarked files of ours read as the release's.
    with pytest.raises(
        PredictionFileError,
        match=r"scene-0-00\.npz: pano_sem has shape \(4, 5, 6\), expected \(6, 5, 4\) for layout 'ours' "
        r'\(\[X, Y, Z\] of the grid \(6, 5, 4\)\)',
    ):
        tool.evaluate(official, ann_file, layout='ours')
    with pytest.raises(
        PredictionFileError,
        match=r"pano_sem has shape \(6, 5, 4\), expected \(4, 5, 6\) for layout 'official' \(\[Z, Y, X\]",
    ):
        tool.evaluate(unmarked, ann_file, layout='official')
    # Files of ours carry the marker: read as the release's layout, the marker names the mistake.
    with pytest.raises(
        PredictionFileError, match=r"records its 'layout' as 'XYZ', but it is read as layout 'official'"
    ):
        tool.evaluate(pred_dir, ann_file, layout='official')
    with pytest.raises(ValueError, match='layout must be one of'):
        tool.evaluate(pred_dir, ann_file, layout='zyx')


def test_a_transposed_grid_with_x_equal_y_is_caught_by_the_marker(tmp_path):
    rng = np.random.default_rng(0)
    grid = (5, 5, 3)  # X == Y: a [Y, X, Z] array has the grid's shape
    sem = rng.integers(0, 18, grid).astype(np.uint8)
    inst = rng.integers(0, 2**40, grid)
    transposed = tmp_path / 'yxz.npz'
    np.savez(
        transposed, pano_sem=sem.transpose(1, 0, 2), pano_inst=inst.transpose(1, 0, 2), layout=np.array('YXZ')
    )
    with pytest.raises(
        PredictionFileError,
        match=r"yxz\.npz records its 'layout' as 'YXZ', but it is read as layout 'ours' \(\[X, Y, Z\]\)",
    ):
        load_prediction(transposed, grid, layout='ours')
    # A cube: our file has exactly the shape the release's layout expects; the marker catches it.
    cube = tmp_path / 'cube.npz'
    save_prediction(cube, np.zeros((4, 4, 4), np.uint8), np.zeros((4, 4, 4), int))
    with pytest.raises(
        PredictionFileError, match=r"cube\.npz records its 'layout' as 'XYZ'.*layout 'official'"
    ):
        load_prediction(cube, (4, 4, 4), layout='official')
    junk = tmp_path / 'junk.npz'
    np.savez(junk, pano_sem=sem, pano_inst=inst, layout=np.array(3))
    with pytest.raises(PredictionFileError, match=r"junk\.npz records its 'layout' as array\(3\)"):
        load_prediction(junk, grid, layout='ours')
    # Without a marker nothing in a file can tell [Y, X, Z] from [X, Y, Z] when X == Y: the
    # stated layout is trusted, never second-guessed from the shapes.
    plain = tmp_path / 'plain.npz'
    _write_plain(plain, sem.transpose(1, 0, 2), inst.transpose(1, 0, 2))
    np.testing.assert_array_equal(load_prediction(plain, grid, layout='ours')[0], sem.transpose(1, 0, 2))


def test_official_files_are_returned_in_grid_order(tmp_path):
    rng = np.random.default_rng(1)
    sem = rng.integers(0, 18, (4, 3, 2)).astype(np.uint8)
    inst = rng.integers(0, 9, (4, 3, 2))
    path = tmp_path / 'official.npz'
    _write_plain(path, sem.transpose(2, 1, 0), np.where(inst == 0, -1, inst - 1).transpose(2, 1, 0))
    for shape in ((4, 3, 2), None):
        loaded_sem, loaded_inst = load_prediction(path, shape, layout='official')
        np.testing.assert_array_equal(loaded_sem, sem)
        np.testing.assert_array_equal(loaded_inst, inst)
        assert loaded_sem.flags.c_contiguous and loaded_sem.dtype == np.uint8
    with pytest.raises(TypeError, match='layout'):
        load_prediction(path, (4, 3, 2))  # the layout must be stated


def test_an_official_file_without_minus_one_is_refused(tmp_path):
    """0 = no instance in a file read as the release's layout would merge every empty voxel into one
    object: refused, naming the file and the convention."""
    sem = np.zeros((2, 3, 4), np.uint8)
    inst = np.zeros((2, 3, 4), np.int64)
    inst[0, 0, 0] = 5
    path = tmp_path / 'zeros.npz'
    _write_plain(path, sem, inst)
    with pytest.raises(PredictionFileError, match=r'zeros\.npz: pano_inst has no -1 anywhere but 23 zeros'):
        load_prediction(path, (4, 3, 2), layout='official')
    # the same file with the release's -1 reads back with 0 = no instance and release id k as k + 1
    _write_plain(path, sem, np.where(inst == 0, -1, inst))
    np.testing.assert_array_equal(
        load_prediction(path, (4, 3, 2), layout='official')[1],
        np.where(inst == 0, 0, inst + 1).transpose(2, 1, 0),
    )


def test_official_track_id_zero_is_an_instance_and_round_trips(tmp_path):
    """The release numbers tracks from 0 (-1 = none): its track 0 must stay an instance of its own,
    distinct from "no instance" and from every other id, and a file read and written back in the
    official layout is the same file."""
    rng = np.random.default_rng(3)
    sem = rng.integers(0, 18, (2, 3, 4)).astype(np.int64)  # stored [Z, Y, X]
    release_inst = np.full((2, 3, 4), -1, np.int64)
    release_inst[0, :2] = 0  # track 0: the first detection query of the scene
    release_inst[1, 2] = 3
    src = tmp_path / 'release' / 'scene-7' / 'tok-3.npz'
    src.parent.mkdir(parents=True)
    np.savez_compressed(src, pano_sem=sem, pano_inst=release_inst, sample_id='tok-3', sequence_id='scene-7')
    grid = (4, 3, 2)
    got_sem, got_inst = load_prediction(src, grid, layout='official')
    # three distinct values: none, the release's track 0, its track 3 (each shifted by one)
    np.testing.assert_array_equal(got_inst, (release_inst + 1).transpose(2, 1, 0))
    assert set(np.unique(got_inst).tolist()) == {0, 1, 4}
    assert int((got_inst == 1).sum()) == int((release_inst == 0).sum())
    dst = tmp_path / 'ours' / 'scene-7' / 'tok-3.npz'
    save_prediction(dst, got_sem, got_inst, layout='official')
    with np.load(dst) as out, np.load(src) as ref:
        assert sorted(out.files) == sorted(ref.files)
        for key in ref.files:
            np.testing.assert_array_equal(out[key], ref[key], err_msg=key)
            assert out[key].dtype == ref[key].dtype, key
    # ours round-trips through the official layout too
    back_sem, back_inst = load_prediction(dst, grid, layout='official')
    np.testing.assert_array_equal(back_inst, got_inst)
    np.testing.assert_array_equal(back_sem, got_sem)
    with pytest.raises(ValueError, match='negative ids'):
        save_prediction(dst, got_sem, got_inst - 1, layout='official')


def test_stored_shape_per_layout():
    assert stored_shape((200, 100, 16), 'ours') == (200, 100, 16)
    assert stored_shape((200, 100, 16), 'official') == (16, 100, 200)
    with pytest.raises(ValueError, match='layout must be one of'):
        stored_shape((2, 2, 2), 'YXZ')
    with pytest.raises(ValueError, match=r'grid shape must be \[X, Y, Z\], got \(2, 2\)'):
        stored_shape((2, 2), 'ours')


def test_save_prediction_writes_the_marker_and_refuses_a_non_grid(tmp_path):
    path = tmp_path / 'p.npz'
    save_prediction(path, np.zeros((2, 3, 4), np.uint8), np.zeros((2, 3, 4), int))
    with np.load(path) as data:
        assert str(data['layout']) == 'XYZ'
    with pytest.raises(ValueError, match=r'pano_sem must be an \[X, Y, Z\] grid, got shape \(6,\)'):
        save_prediction(path, np.zeros(6, np.uint8), np.zeros(6, int))


# ---------------------------------------------------------------- the command line
def test_the_command_line_needs_the_layout_and_names_bad_files_without_a_traceback(
    dataset, tmp_path, monkeypatch, capsys
):
    frames, pred_dir, ann_file = dataset
    script = osp.join(REPO_ROOT, 'tools', 'eval_predictions.py')
    monkeypatch.setattr(sys, 'argv', [script, str(pred_dir), '--ann-file', str(ann_file)])
    with pytest.raises(SystemExit) as info:
        runpy.run_path(script, run_name='__main__')
    assert info.value.code == 2 and '--layout' in capsys.readouterr().err
    bad = tmp_path / 'bad.pkl'
    bad.write_bytes(b'not a pickle')
    for ann, match in ((bad, 'cannot be read'), (tmp_path / 'absent.pkl', 'is missing')):
        monkeypatch.setattr(sys, 'argv', [script, str(pred_dir), '--layout', 'ours', '--ann-file', str(ann)])
        with pytest.raises(SystemExit, match=rf'^error: info file {re.escape(str(ann))} {match}'):
            runpy.run_path(script, run_name='__main__')
