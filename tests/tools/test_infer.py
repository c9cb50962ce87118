"""``tools/infer.py``: scenes of an info file through the inferencer, files, latency, layouts."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lags.evaluation.functional.prediction_io import load_prediction, prediction_path
from tests.apis.world import (
    SMALL_MODEL,
    SMOKE_S2,
    VAL_INFOS,
    shared_inferencer,
    shared_online,
    shared_world,
    tool,
)


@pytest.fixture(scope='module')
def setup(tmp_path_factory):
    world = shared_world(tmp_path_factory)
    inferencer = shared_inferencer(world)
    ckpt = tmp_path_factory.mktemp('ckpt') / 'smoke.pth'
    torch.save({'state_dict': inferencer.model.state_dict()}, ckpt)
    return world, inferencer, str(ckpt)


def _opts() -> list[str]:
    return ['--cfg-options', *(f'{k}={v}' for k, v in SMALL_MODEL.items())]


def test_infer_writes_the_inferencers_predictions_and_prints_latency(setup, tmp_path, capsys):
    world, inferencer, ckpt = setup
    infer = tool('infer')
    out = tmp_path / 'pred'
    summary = infer.main(
        [
            SMOKE_S2,
            ckpt,
            '--ann-file',
            f'{world}/{VAL_INFOS}',
            '--out',
            str(out),
            '--max-frames',
            '2',
            *_opts(),
        ]
    )
    printed = capsys.readouterr().out
    assert (
        'frame 1/2' in printed and 'frame 2/2' in printed and ' ms ' in printed and 'peak memory' in printed
    )
    assert summary['frames'] == 2 and summary['median_frame_s'] > 0 and summary['peak_rss_mib'] > 0
    # the same weights and seed as a fresh inferencer stepping the same frames
    for ref in shared_online(world)[:2]:
        sem, inst = load_prediction(prediction_path(out, ref['scene'], ref['token']), layout='ours')
        np.testing.assert_array_equal(sem, ref['pano_sem'])
        np.testing.assert_array_equal(inst, ref['pano_inst'])


def test_infer_fresh_weights_are_announced_and_frames_dir_is_read(setup, tmp_path, capsys):
    world, _, _ = setup
    # --frames DIR: every *.pkl in the folder, paths relative to it (the world's root holds two)
    tool('infer').main([SMOKE_S2, '--frames', world, '--out', str(tmp_path), '--max-frames', '1', *_opts()])
    assert 'no checkpoint: running the fresh weights' in capsys.readouterr().out
    assert len(list(tmp_path.rglob('*.npz'))) == 1


def test_infer_refuses_unwritable_layout_and_missing_inputs(setup, tmp_path):
    world, _, _ = setup
    infer = tool('infer')
    # a save_prediction without a layout argument writes 'ours' only
    assert infer.writable_layouts(lambda path, sem, inst: None) == ('ours',)
    assert infer.writable_layouts(lambda path, sem, inst, *, layout='ours': None) == ('ours', 'official')
    with pytest.raises(SystemExit, match='does not exist'):
        infer.main([SMOKE_S2, '--ann-file', str(tmp_path / 'none.pkl'), '--out', str(tmp_path)])
    with pytest.raises(SystemExit, match='holds no'):
        infer.main([SMOKE_S2, '--frames', str(tmp_path), '--out', str(tmp_path)])
    with pytest.raises(SystemExit, match='checkpoint file'):
        infer.main([SMOKE_S2, str(tmp_path / 'x.pth'), '--frames', world, '--out', str(tmp_path)])


def test_infer_rerun_flag_writes_a_recording(setup, tmp_path):
    pytest.importorskip('rerun', reason='Rerun recordings need the vis extra (pip install -e .[vis])')
    import rerun.dataframe as rdf

    world, _, ckpt = setup
    rrd = tmp_path / 'run.rrd'
    tool('infer').main(
        [
            SMOKE_S2,
            ckpt,
            '--ann-file',
            f'{world}/{VAL_INFOS}',
            '--out',
            str(tmp_path / 'p'),
            '--max-frames',
            '1',
        ]
        + ['--rerun', str(rrd), *_opts()]
    )
    table = rdf.load_recording(str(rrd)).view(index='frame', contents='/world/**').select().read_all()
    assert table.column('frame').to_pylist() == [0]


def test_infer_official_layout_where_a_writer_exists(setup, tmp_path):
    from lags.evaluation.functional.prediction_io import save_prediction

    world, _, ckpt = setup
    infer = tool('infer')
    args = [SMOKE_S2, ckpt, '--ann-file', f'{world}/{VAL_INFOS}', '--out', str(tmp_path), '--max-frames', '1']
    args += ['--layout', 'official', *_opts()]
    if 'official' not in infer.writable_layouts(save_prediction):
        with pytest.raises(SystemExit, match='no writer for it yet'):
            infer.main(args)
        return
    infer.main(args)
    ref = shared_online(world)[0]
    sem, inst = load_prediction(prediction_path(tmp_path, ref['scene'], ref['token']), layout='official')
    np.testing.assert_array_equal(sem, ref['pano_sem'])
    np.testing.assert_array_equal(inst, ref['pano_inst'])


def test_infer_overwrite_clears_the_older_run_and_gives_the_same_files(setup, tmp_path):
    """A non-empty --out is refused (tests/reliability: the fault sweep); with --overwrite the older
    run's prediction files go (a scene the new run does not write too) and the new files equal a run
    into an empty folder."""
    import os.path as osp

    world, _, _ = setup
    s1 = osp.join(osp.dirname(SMOKE_S2), 'lags-smoke_r18_1xb1-30e_synthetic-stage1.py')
    args = [s1, '--ann-file', f'{world}/{VAL_INFOS}', '--max-frames', '2', *_opts()]
    fresh, used = tmp_path / 'fresh', tmp_path / 'used'
    torch.manual_seed(0)
    tool('infer').main([*args, '--out', str(fresh)])
    stale = used / 'old_scene' / 'old_token.npz'
    stale.parent.mkdir(parents=True)
    stale.write_bytes(b'an older run')
    (used / 'notes.txt').write_text('kept: not a prediction file')
    with pytest.raises(SystemExit, match='not empty'):
        tool('infer').main([*args, '--out', str(used)])
    assert stale.exists()
    torch.manual_seed(0)
    tool('infer').main([*args, '--out', str(used), '--overwrite'])
    assert not stale.parent.exists() and (used / 'notes.txt').exists()
    written = sorted(p.relative_to(fresh) for p in fresh.rglob('*.npz'))
    assert len(written) == 2 and written == sorted(p.relative_to(used) for p in used.rglob('*.npz'))
    for rel in written:
        a = load_prediction(fresh / rel, layout='ours')
        b = load_prediction(used / rel, layout='ours')
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
