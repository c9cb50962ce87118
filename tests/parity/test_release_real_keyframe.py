"""The released nuScenes models end to end on a real keyframe: a checkpoint synthesised from each
nuScenes manifest (the fixtures' weight rule, official key names, Lightning layout) is converted by
``tools/convert_official_checkpoint.py`` and run by ``tools/infer.py`` (``LaGSInferencer``) with its
paper config on the real nuScenes keyframe (six 1600 x 900 images and their calibration), twice.

What is checked are properties, not values (the weights are random, so the predictions may be
degenerate, e.g. one class everywhere): the prediction files exist in the layouts the tools write
and read back as the grid's shape; semantics are integer classes of the model; instance ids are
non-negative integers; every float output (track scores, boxes, velocities, the Gaussians) is finite;
and a second run, a fresh inferencer in another process with the same seed (the test-time Gaussian
sampling draws from torch's generator, seeded by the inferencer), gives identical volumes.

``tools/test.py`` is not used: it scores against Occ3D labels, which the keyframe has none of (its info
entry holds no ``occ_path`` nor scene / frame keys; the dataset refuses it).

The keyframe folder is ``$LAGS_NUSCENES_DEMO`` (default ``../shared/data/nuscenes-demo`` beside the
repository); the test skips where it or the manifests are absent. Full-size models on CPU: marked
``full_size`` (each case builds the model twice; ``-s`` prints its wall time and the tool's peak RSS).
"""

from __future__ import annotations

import gc
import glob
import inspect
import os
import os.path as osp
import re
import resource
import time

import numpy as np
import pytest
import torch

from tests.conftest import NUSCENES_DEMO, PYTHON, REPO_ROOT, run_cli
from tests.parity.official import EXPERIMENTS, load_manifest, official_state
from tests.parity.test_official_checkpoint import _config, _lightning

DEMO_DIR = os.environ.get('LAGS_NUSCENES_DEMO', NUSCENES_DEMO)
#: The released nuScenes experiments (manifest names).
NUSCENES = sorted(name for name, (_, dataset, _) in EXPERIMENTS.items() if dataset == 'nus')
#: Seed of the weight rule (any seed works: only finiteness and determinism are checked).
WEIGHT_SEED = 'keyframe'
#: The global generator's seed before the second run (the inferencer keeps its own random stream).
OUTSIDE_SEED = 12345
#: Per-command timeout (s) of the tool runs: generous for a full-size V99 on one slow core.
TOOL_TIMEOUT_S = 1800


def _demo_info() -> str:
    if not osp.isdir(DEMO_DIR):
        pytest.skip(f'nuScenes keyframe folder {DEMO_DIR} is absent (set LAGS_NUSCENES_DEMO)')
    infos = sorted(glob.glob(osp.join(DEMO_DIR, '*.pkl')))
    if len(infos) != 1:
        pytest.skip(f'{DEMO_DIR} must hold exactly one info file (*.pkl), holds {len(infos)}')
    return infos[0]


def _peak_rss_mib(stdout: str) -> float:
    """The peak RSS that tools/infer.py prints in its summary line."""
    found = re.search(r'peak memory \(RSS\) (\d+) MiB', stdout)
    assert found, f'tools/infer.py printed no peak memory line:\n{stdout[-2000:]}'
    return float(found.group(1))


def _assert_well_formed(pred: dict, grid_shape: tuple[int, ...], num_classes: int) -> None:
    """Shape, dtype and range of one frame's output; every float output finite."""
    sem, inst = pred['pano_sem'], pred['pano_inst']
    for name, arr in (('pano_sem', sem), ('pano_inst', inst)):
        assert arr.shape == grid_shape, f'{name} has shape {arr.shape}, the grid is {grid_shape}'
        assert np.issubdtype(arr.dtype, np.integer), f'{name} has dtype {arr.dtype}, not an integer type'
    assert 0 <= int(sem.min()) and int(sem.max()) < num_classes, (
        f'pano_sem spans [{sem.min()}, {sem.max()}], the model has {num_classes} classes'
    )
    assert int(inst.min()) >= 0, f'pano_inst has a negative id {inst.min()} (0 means no instance)'
    tracks = pred['tracks']
    k = len(tracks['id'])
    assert np.issubdtype(tracks['id'].dtype, np.integer) and np.issubdtype(tracks['label'].dtype, np.integer)
    assert len(np.unique(tracks['id'])) == k, f'repeated track ids {tracks["id"]}'
    assert ((0 <= tracks['label']) & (tracks['label'] < num_classes)).all(), tracks['label']
    floats = {f'tracks.{key}': tracks[key] for key in ('score', 'box', 'velocity')}
    assert all(len(v) == k for v in floats.values()), {n: v.shape for n, v in floats.items()}
    gaussians = pred['gaussians']
    assert gaussians is not None, 'the encoder gave no Gaussians'
    floats.update(
        {
            f'gaussians.{key}': v
            for key, v in gaussians.items()
            if isinstance(v, np.ndarray) and v.dtype.kind == 'f'
        }
    )
    assert len(gaussians['means']) == sum(gaussians['stream_sizes']) > 0
    for name, value in floats.items():
        assert np.isfinite(value).all(), f'{name}: {int((~np.isfinite(value)).sum())} non-finite values'


def run_case(name: str, tmp_path, cfg_options: dict | None = None) -> dict:
    """Synthesise, convert, run twice; returns the measurements. ``cfg_options``: for development at
    small sizes only (they must keep the parameter shapes)."""
    from lags.apis import LaGSInferencer, info_file_frames
    from lags.evaluation.functional.prediction_io import load_prediction, prediction_path

    info = _demo_info()
    manifest = load_manifest(name)
    config = _config(name)
    options = ['--cfg-options', *(f'{k}={v}' for k, v in cfg_options.items())] if cfg_options else []
    timings = {}

    # 1. a released-layout checkpoint, converted by the tool (strictly checked against the config)
    t0 = time.perf_counter()
    src, dst = tmp_path / f'{name}.ckpt', tmp_path / f'{name}.pth'
    state = official_state([''], seed=WEIGHT_SEED, manifest=manifest, strip=False)
    assert len(state) == len(manifest['entries'])
    torch.save(_lightning(state), src)
    del state
    run_cli([PYTHON, osp.join(REPO_ROOT, 'tools', 'convert_official_checkpoint.py'), str(src), str(dst)]
            + ['--config', config, *options], timeout=TOOL_TIMEOUT_S)  # fmt: skip
    src.unlink()  # a full-size release is ~1 GB (EMA and raw weights)
    timings['convert_s'] = time.perf_counter() - t0

    # 2. run 1: tools/infer.py, official layout ([Z, Y, X]), the inferencer's default seed
    t0 = time.perf_counter()
    official_dir = tmp_path / 'pred_official'
    proc = run_cli(
        [PYTHON, osp.join(REPO_ROOT, 'tools', 'infer.py'), config, str(dst), '--ann-file', info]
        + ['--out', str(official_dir), '--layout', 'official', '--device', 'cpu', *options],
        timeout=TOOL_TIMEOUT_S,
    )
    timings['infer_tool_s'] = time.perf_counter() - t0
    timings['infer_tool_peak_rss_mib'] = _peak_rss_mib(proc.stdout)

    # 3. run 2: a fresh in-process inferencer, the same seed as the tool's, 'ours' layout ([X, Y, Z]);
    # the global random state is changed first: the inferencer must not depend on it
    t0 = time.perf_counter()
    frames = info_file_frames(info)
    seed = inspect.signature(LaGSInferencer).parameters['seed'].default
    assert seed is not None, 'tools/infer.py runs an unseeded inferencer: its runs cannot be repeated'
    torch.manual_seed(OUTSIDE_SEED)
    inferencer = LaGSInferencer(config, str(dst), device='cpu', cfg_options=cfg_options, seed=seed)
    grid_shape = tuple(int(v) for v in inferencer.model.grid.shape)
    num_classes = int(inferencer.model.encoder.num_classes)
    ours_dir = tmp_path / 'pred_ours'
    preds = inferencer(frames, return_gaussians=True, out_dir=str(ours_dir))['predictions']
    del inferencer
    gc.collect()
    timings['inferencer_s'] = time.perf_counter() - t0

    assert len(preds) == len(frames)
    for pred in preds:
        _assert_well_formed(pred, grid_shape, num_classes)
        for layout, folder in (('official', official_dir), ('ours', ours_dir)):
            path = prediction_path(folder, pred['scene'], pred['token'])
            assert path.is_file(), f'{layout} prediction file {path} was not written'
            sem, inst = load_prediction(path, grid_shape, layout=layout)
            np.testing.assert_array_equal(sem, pred['pano_sem'], err_msg=f'{layout}: semantics differ')
            np.testing.assert_array_equal(inst, pred['pano_inst'], err_msg=f'{layout}: instance ids differ')
        timings['classes'] = int(len(np.unique(pred['pano_sem'])))
        timings['instances'] = int(len(np.unique(pred['pano_inst'])) - (pred['pano_inst'] == 0).any())
    return timings


@pytest.mark.full_size
@pytest.mark.parametrize('name', NUSCENES)
def test_a_converted_release_runs_the_real_keyframe_twice_identically(name, tmp_path):
    t0 = time.perf_counter()
    timings = run_case(name, tmp_path)
    timings['total_s'] = time.perf_counter() - t0
    # ru_maxrss: KiB on Linux; the pytest process's peak so far (the tool's own is infer_tool_peak_rss_mib)
    timings['pytest_peak_rss_mib'] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        f'\n{name}: '
        + ', '.join(f'{k} {v:.1f}' if isinstance(v, float) else f'{k} {v}' for k, v in timings.items())
    )
