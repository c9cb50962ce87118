"""Bad inputs of the tool surfaces (issue 25) for the fault sweep (tests/reliability/test_fault_sweep.py):
makers (tmp_path -> bad input) and runners (bad input -> the operation under test).

The converter, ``track_offline.py``, ``infer.py``, ``visualize_rerun.py``, the config overrides of
``train.py`` / ``test.py`` and the inferencer's frame checks. Every input is tiny (a 4 x 3 x 2 grid,
a one-tensor checkpoint, one JPEG of 64 x 64 pixels); the runners of the tools also check that
nothing was written by a refused run. A refusal is a ``SystemExit`` whose text is the message.
"""

from __future__ import annotations

import io
import os.path as osp
import pickle
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..apis.world import tool
from ..conftest import REPO_ROOT

GRID = (4, 3, 2)  # (X, Y, Z) voxels of 1 m: the track_offline infos' occ_range / voxel_size
SCENE = 's'
SMOKE_S1 = osp.join(REPO_ROOT, 'configs', 'lags', 'lags-smoke_r18_1xb1-30e_synthetic-stage1.py')
PAPER_R50_S1 = osp.join(REPO_ROOT, 'configs', 'lags', 'lags-2s_r50_8xb1-12e_occ3d-nus-panoptic-stage1.py')
#: The smallest release: its manifest gives the keys / shapes of a full checkpoint.
SMALLEST = 'lags_2s-r50-nusc-f1'
#: A key of the released depth net, and where it lands in our model.
VICTIM_KEY, VICTIM_OURS = 'depth_net.depth_conv.4.weight', 'view_transformer.depth_head.'


def _nothing_new(folder: Path, before: set[str]) -> None:
    new = {str(p) for p in folder.rglob('*')} - before
    assert not new, f'a refused run wrote {sorted(new)}'


def _files(folder: Path) -> set[str]:
    return {str(p) for p in folder.rglob('*')}


# ================================================================ the checkpoint converter
def _lightning(state: dict) -> dict:
    return {'state_dict': state, 'pytorch-lightning_version': '2.6.6', 'epoch': 11, 'global_step': 1}


def tiny_release(**change: torch.Tensor) -> Callable[[Path], list[str]]:
    """Converter arguments [SRC, DST] of a two-tensor 'release' (the variant markers of R50 nuScenes
    stage 1), with ``change`` (official key -> tensor) applied."""

    def make(tmp_path: Path) -> list[str]:
        state = {
            'img_backbone.conv1.weight': torch.zeros(4, 3, 1, 1),
            'voxel_predictor.2.weight': torch.zeros(18, 4, 1, 1, 1),
            **change,
        }
        torch.save(_lightning(state), tmp_path / 'release.ckpt')
        return [str(tmp_path / 'release.ckpt'), str(tmp_path / 'out.pth')]

    return make


def nan_at(shape: tuple, index: tuple) -> torch.Tensor:
    t = torch.zeros(shape)
    t[index] = float('nan')
    return t


def with_args(make: Callable[[Path], list[str]], *extra: str) -> Callable[[Path], list[str]]:
    return lambda tmp_path: [*make(tmp_path), *extra]


def output_at(make: Callable[[Path], list[str]], where: str) -> Callable[[Path], list[str]]:
    """The converter arguments with DST replaced: ``'folder'`` (an existing folder) or
    ``'under_a_file'`` (a path whose parent is a file)."""

    def build(tmp_path: Path) -> list[str]:
        src, _ = make(tmp_path)[:2]
        if where == 'folder':
            (tmp_path / 'out_dir').mkdir()
            return [src, str(tmp_path / 'out_dir')]
        (tmp_path / 'a_file').write_text('x')
        return [src, str(tmp_path / 'a_file' / 'out.pth')]

    return build


def full_release(change: str) -> Callable[[Path], list[str]]:
    """[SRC, DST] of a whole released checkpoint (the manifest's keys and shapes; zero tensors
    broadcast from one element, so the file is small) with ``change``: ``'missing'`` drops
    :data:`VICTIM_KEY`, ``'shape'`` gives it a wrong shape, ``'none'`` keeps it valid."""

    def make(tmp_path: Path) -> list[str]:
        from ..parity.official import load_manifest

        state = {}
        for entry in load_manifest(SMALLEST)['entries']:  # skips where the manifests are absent
            dtype = torch.int64 if entry['dtype'].startswith('int') else torch.float32
            state[entry['name']] = torch.zeros((), dtype=dtype).expand(entry['shape'])
        if change == 'missing':
            del state[VICTIM_KEY]
        elif change == 'shape':
            state[VICTIM_KEY] = torch.zeros(7, 256, 1, 1)
        src = tmp_path / f'{SMALLEST}.ckpt'
        torch.save(_lightning(state), src)
        return [str(src), str(tmp_path / 'out.pth')]

    return make


def convert(args: list[str]) -> Any:
    """tools/convert_official_checkpoint.py ARGS; a refusal must leave no output and no temp file."""
    dst = Path(args[1])
    folder = dst.parent if dst.parent.is_dir() else Path(args[0]).parent
    before = _files(folder)
    try:
        return tool('convert_official_checkpoint').main(args)
    except SystemExit:
        _nothing_new(folder, before)
        raise


# ================================================================ tools/track_offline.py
def _track_split(tmp_path: Path, *, frames=None, preds=None, info_bytes: bytes | None = None) -> tuple:
    """(pred_dir, out_dir, info file) of scene 's': ``frames`` infos (default two, frame_idx 0, 1)
    and ``preds`` {token: (sem, inst)} prediction files in layout 'ours'."""
    from lags.evaluation.functional import prediction_path, save_prediction

    if frames is None:
        frames = [dict(token=f't{i}', scene_token=SCENE, frame_idx=i, ego2global=np.eye(4)) for i in range(2)]
    if preds is None:
        inst = np.zeros(GRID, np.int32)
        inst[0, 0, 0] = 1
        preds = {f['token']: (np.full(GRID, 4, np.uint8), inst) for f in frames if 'token' in f}
    for token, (sem, inst) in preds.items():
        path = prediction_path(tmp_path / 'preds', SCENE, token)
        if sem is None:  # a raw file bypassing the writer's checks
            path.parent.mkdir(parents=True, exist_ok=True)
            np.savez(path, **inst)
        else:
            save_prediction(path, sem, inst)
    ann = tmp_path / 'infos_val.pkl'
    metainfo = dict(occ_range=[0, 0, 0, *GRID], voxel_size=[1.0, 1.0, 1.0], occ_frame='ego')
    ann.write_bytes(
        info_bytes if info_bytes is not None else pickle.dumps(dict(metainfo=metainfo, data_list=frames))
    )
    return tmp_path / 'preds', tmp_path / 'out', ann


def track_split(**kwargs) -> Callable[[Path], tuple]:
    return lambda tmp_path: _track_split(tmp_path, **kwargs)


def negative_ids(tmp_path: Path) -> tuple:
    inst = np.zeros(GRID, np.int32)
    inst[0, 0, 0], inst[1, 0, 0] = 1, -3
    return _track_split(
        tmp_path, preds={'t0': (np.full(GRID, 4, np.uint8), inst), 't1': (np.full(GRID, 4, np.uint8), inst)}
    )


def wrong_grid_prediction(tmp_path: Path) -> tuple:
    shape = (4, 3, 3)
    preds = {t: (np.full(shape, 4, np.uint8), np.zeros(shape, np.int32)) for t in ('t0', 't1')}
    return _track_split(tmp_path, preds=preds)


def frame_listed_twice(tmp_path: Path) -> tuple:
    frame = dict(token='t0', scene_token=SCENE, frame_idx=0, ego2global=np.eye(4))
    return _track_split(tmp_path, frames=[frame, dict(frame)])


def info_without_frame_idx(tmp_path: Path) -> tuple:
    return _track_split(tmp_path, frames=[dict(token='t0', scene_token=SCENE, ego2global=np.eye(4))])


def track_offline(split: tuple, method: str = 'perframe') -> int:
    """track_offline.track on a split; a refusal must leave OUT_DIR absent."""
    pred_dir, out_dir, ann = split
    try:
        return tool('track_offline').track(method, pred_dir, out_dir, ann, layout='ours')
    except Exception:
        assert not out_dir.exists(), f'a refused run wrote {sorted(map(str, out_dir.rglob("*")))}'
        raise


# ================================================================ tools/infer.py, visualize_rerun.py
def infer_args(*extra: str, out: str = 'empty', info: str = 'valid') -> Callable[[Path], list[str]]:
    """infer.py arguments (smoke config, no checkpoint) with --out ``'empty'`` (absent) or
    ``'used'`` (an older run's file in it), and an info file ``'valid'`` (frames not needed: every
    case here is refused before they are read), ``'empty'`` (an empty data_list) or ``'no_data_list'``."""

    def make(tmp_path: Path) -> list[str]:
        ann = tmp_path / 'infos.pkl'
        payload = {
            'valid': dict(metainfo={}, data_list=[dict(token='t0')]),
            'empty': dict(metainfo={}, data_list=[]),
            'no_data_list': dict(metainfo={}, infos=[dict(token='t0')]),
        }[info]
        ann.write_bytes(pickle.dumps(payload))
        if out == 'used':
            (tmp_path / 'out' / 'old_scene').mkdir(parents=True)
            (tmp_path / 'out' / 'old_scene' / 'old_token.npz').write_bytes(b'an older run')
        return [SMOKE_S1, '--ann-file', str(ann), '--out', str(tmp_path / 'out'), *extra]

    return make


def infer(args: list[str]) -> Any:
    """tools/infer.py ARGS; a refusal must leave --out as it was."""
    out = Path(args[args.index('--out') + 1])
    before = _files(out) if out.exists() else None
    try:
        return tool('infer').main(args)
    except SystemExit:
        assert (_files(out) if out.exists() else None) == before, 'a refused run changed --out'
        raise


def rerun_args(*extra: str) -> Callable[[Path], list[str]]:
    def make(tmp_path: Path) -> list[str]:
        ann = tmp_path / 'infos.pkl'
        ann.write_bytes(pickle.dumps(dict(metainfo={}, data_list=[dict(token='t0')])))
        return [SMOKE_S1, '--ann-file', str(ann), '--out', str(tmp_path / 'run.rrd'), *extra]

    return make


def visualize_rerun(args: list[str]) -> Any:
    out = Path(args[args.index('--out') + 1])
    try:
        return tool('visualize_rerun').main(args)
    except SystemExit:
        assert not out.exists(), 'a refused run wrote the recording'
        raise


# ================================================================ config overrides (train.py, test.py)
def train_args(*options: str, config: Callable[[Path], str] | None = None) -> Callable[[Path], list[str]]:
    """train.py arguments: the smoke stage-1 config (or ``config(tmp_path)``), --work-dir in
    tmp_path, ``--cfg-options OPTIONS``."""

    def make(tmp_path: Path) -> list[str]:
        cfg = SMOKE_S1 if config is None else config(tmp_path)
        opts = ['--cfg-options', *options] if options else []
        return [cfg, '--work-dir', str(tmp_path / 'work'), *opts]

    return make


def config_with_hook_typo(tmp_path: Path) -> str:
    path = tmp_path / 'my_config.py'
    path.write_text(f'_base_ = [{SMOKE_S1!r}]\ndefault_hooks = dict(checkpoint=dict(save_optimizr=False))\n')
    return str(path)


def train(args: list[str]) -> Any:
    """tools/train.py ARGS; a refusal must leave the work dir absent."""
    work = Path(args[args.index('--work-dir') + 1])
    try:
        return tool('train').main(args)
    except SystemExit:
        assert not work.exists(), f'a refused run wrote {sorted(map(str, work.rglob("*")))}'
        raise


def testpy_args(*options: str) -> Callable[[Path], list[str]]:
    def make(tmp_path: Path) -> list[str]:
        ckpt = tmp_path / 'epoch_1.pth'
        torch.save({'state_dict': {}}, ckpt)
        return [SMOKE_S1, str(ckpt), '--work-dir', str(tmp_path / 'work'), '--cfg-options', *options]

    return make


def run_test(args: list[str]) -> Any:
    work = Path(args[args.index('--work-dir') + 1])
    try:
        return tool('test').main(args)
    except SystemExit:
        assert not work.exists()
        raise


def inferencer_with(**cfg_options: Any) -> Callable[[Path], dict]:
    return lambda _tmp_path: cfg_options


def build_inferencer(cfg_options: dict) -> Any:
    from lags.apis import LaGSInferencer

    return LaGSInferencer(SMOKE_S1, cfg_options=cfg_options)


# ================================================================ inferencer frames
def _jpeg(tmp_path: Path, name: str = 'CAM_FRONT.jpg', keep: float | int = 1.0) -> str:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8)).save(
        buffer, 'JPEG'
    )
    raw = buffer.getvalue()
    raw = raw[:keep] if isinstance(keep, int) else raw[: int(len(raw) * keep)]
    (tmp_path / name).write_bytes(raw)
    return str(tmp_path / name)


def jpeg(keep: float | int = 1.0) -> Callable[[Path], str]:
    """A 64 x 64 JPEG, cut to ``keep`` (a fraction, or a byte count)."""
    return lambda tmp_path: _jpeg(tmp_path, keep=keep)


def online_frame(image: Callable[[Path], str] | None = None, **over: Any) -> Callable[[Path], dict]:
    """A one-camera online frame (CAM_FRONT ``image(tmp_path)``, identity poses), keys replaced."""

    def make(tmp_path: Path) -> dict:
        path = (image or jpeg())(tmp_path)
        frame = dict(
            images={'CAM_FRONT': path},
            cam2img={'CAM_FRONT': np.array([[10.0, 0, 32], [0, 10.0, 32], [0, 0, 1]])},
            cam2ego={'CAM_FRONT': np.eye(4)},
            lidar2ego=np.eye(4),
            ego2global=np.eye(4),
            timestamp=0.0,
        )
        frame.update(over)
        return frame

    return make


def validate_online_frame(frame: dict) -> Any:
    from lags.apis import validate_frame

    return validate_frame(frame, ('CAM_FRONT',), None)


def info_frames_with_limit(limit: int) -> Callable[[str], Any]:
    def run(ann_file: str) -> Any:
        from lags.apis import info_file_frames

        return info_file_frames(ann_file, limit=limit)

    return run


def info_file(tmp_path: Path) -> str:
    path = tmp_path / 'infos.pkl'
    path.write_bytes(
        pickle.dumps(
            dict(metainfo={}, data_list=[dict(token='t0', images={}, ego2global=np.eye(4), timestamp=0.0)])
        )
    )
    return str(path)
