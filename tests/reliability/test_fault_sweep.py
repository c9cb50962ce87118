"""The fault sweeps of issues 17 and 25 as a table: bad inputs as an operator meets them, one line each.

Every case builds its bad input in ``tmp_path``, runs one operation on it and checks that it fails
with the expected exception type and a message naming what is at fault (the file, key, dtype,
shape or value). Cases covered before the sweep (missing / truncated prediction files, a deleted
image, a typo in a config's module type, a truncated checkpoint) are kept here so they stay good.

Issue 25 adds the tool surfaces (converter, track_offline.py, infer.py, visualize_rerun.py,
--cfg-options of train.py / test.py / the inferencer, online frames; makers and runners in
``surfaces.py``, whose runners also check that a refused run wrote nothing) and, after the table,
the same surfaces with valid inputs, which must run as before (same outputs, same ids).

The whole module runs in about 15 s on CPU (the two whole-checkpoint cases build the paper R50 model
to compare keys and shapes, ~2 s each); keep new cases small (tiny grids, tiny tensors).
"""

# ruff: noqa: E501  (the table below keeps one case per line, however long)

from __future__ import annotations

import pickle
import struct
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from mmengine.config import Config
from mmengine.registry import init_default_scope

from lags.apis import FrameError

from ..evaluation import faults as ev
from . import surfaces as sf

init_default_scope('mmdet3d')

GRID = (4, 3, 2)  # (X, Y, Z) of every labels / prediction file built here
ZIP_LOCAL_HEADER_BYTES = 30  # a zip member's local header, ending with its name / extra lengths


@dataclass(frozen=True)
class Case:
    """One bad input: ``run(make(tmp_path))`` must raise ``expects[0]`` with every string of
    ``expects[1:]`` in its message."""

    name: str
    make: Callable[[Path], Any]  # tmp_path -> the bad input (a path, a config, op arguments)
    run: Callable[[Any], Any]  # the operation under test, given what ``make`` returned
    expects: tuple  # (exception type, substring, substring, ...)


# ================================================================ makers: tmp_path -> bad input
def _labels(tmp_path: Path, **over) -> str:
    arrays = dict(
        semantics=np.full(GRID, 17, np.uint8),
        instances=np.zeros(GRID, np.int32),
        mask_camera=np.ones(GRID, np.uint8),
        mask_lidar=np.zeros(GRID, np.uint8),
    )
    arrays.update(over)
    path = tmp_path / 'labels.npz'
    np.savez(path, **{k: v for k, v in arrays.items() if v is not None})
    return str(path)


def _truncate(path: str, keep: float = 0.5) -> str:
    raw = Path(path).read_bytes()
    Path(path).write_bytes(raw[: int(len(raw) * keep)])
    return path


def _flip_bytes_of(path: str, key: str) -> str:
    """Damages the stored data of ``key`` inside an uncompressed .npz (its CRC no longer matches)."""
    with zipfile.ZipFile(path) as archive:
        member = archive.getinfo(f'{key}.npy')
    raw = bytearray(Path(path).read_bytes())
    start = member.header_offset + ZIP_LOCAL_HEADER_BYTES
    name_len, extra_len = struct.unpack('<HH', raw[start - 4 : start])
    at = start + name_len + extra_len + member.compress_size - 4  # the member's last data bytes
    raw[at : at + 4] = bytes(255 - b for b in raw[at : at + 4])
    Path(path).write_bytes(bytes(raw))
    return path


def labels(**over) -> Callable[[Path], str]:
    """A labels.npz with arrays replaced (``key=None`` drops the key)."""
    return lambda tmp_path: _labels(tmp_path, **over)


def text_file(name: str, content: bytes = b'this is not the format you are looking for') -> Callable:
    """A file of the given name holding ``content`` (default: text, i.e. no known format)."""

    def make(tmp_path: Path) -> str:
        (tmp_path / name).write_bytes(content)
        return str(tmp_path / name)

    return make


def truncated(make: Callable[[Path], str], keep: float = 0.5) -> Callable[[Path], str]:
    """The file of ``make``, cut to ``keep`` of its bytes."""
    return lambda tmp_path: _truncate(make(tmp_path), keep)


def damaged_key(make: Callable[[Path], str], key: str) -> Callable[[Path], str]:
    """The (uncompressed) .npz of ``make`` with the bytes of ``key`` damaged."""
    return lambda tmp_path: _flip_bytes_of(make(tmp_path), key)


def missing(name: str) -> Callable[[Path], str]:
    """The path of a file that does not exist."""
    return lambda tmp_path: str(tmp_path / name)


def info_file(tmp_path: Path) -> str:
    frames = [dict(token=f't{i}', scene_token='s', frame_idx=i) for i in range(50)]
    (tmp_path / 'infos_train.pkl').write_bytes(pickle.dumps(dict(metainfo={}, data_list=frames)))
    return str(tmp_path / 'infos_train.pkl')


def prediction(**over) -> Callable[[Path], str]:
    def make(tmp_path: Path) -> str:
        arrays = {'pano_sem': np.zeros(GRID, np.uint8), 'pano_inst': np.zeros(GRID, np.int32), **over}
        np.savez(tmp_path / 'pred.npz', **{k: v for k, v in arrays.items() if v is not None})
        return str(tmp_path / 'pred.npz')

    return make


def checkpoint(tmp_path: Path) -> str:
    torch.save(
        dict(state_dict=torch.nn.Linear(64, 64).state_dict(), meta=dict(epoch=1)), tmp_path / 'epoch_1.pth'
    )
    return str(tmp_path / 'epoch_1.pth')


def checkpoint_of(state_dict: Callable[[], Any]) -> Callable[[Path], str]:
    """An epoch_1.pth whose ``state_dict`` entry is ``state_dict()`` (another model's, a tensor...)."""

    def make(tmp_path: Path) -> str:
        torch.save(dict(state_dict=state_dict(), meta=dict(epoch=1)), tmp_path / 'epoch_1.pth')
        return str(tmp_path / 'epoch_1.pth')

    return make


def config_file(text: str) -> Callable[[Path], str]:
    def make(tmp_path: Path) -> str:
        (tmp_path / 'my_config.py').write_text(text)
        return str(tmp_path / 'my_config.py')

    return make


def image_sample(make_image: Callable[[Path], str]) -> Callable[[Path], dict]:
    """The results dict of a one-camera sample whose CAM_FRONT image is ``make_image``'s file."""

    def make(tmp_path: Path) -> dict:
        cam = dict(img_path=make_image(tmp_path), cam2img=np.eye(3), lidar2cam=np.eye(4))
        return dict(token='tok', images=dict(CAM_FRONT=cam), ego2global=np.eye(4))

    return make


def splat_args(dtype=torch.float32, **change) -> Callable[[Path], dict]:
    """gaussian_splat arguments of two valid Gaussians, with ``change[name](tensor)`` applied."""

    def make(_tmp_path: Path) -> dict:
        gen = torch.Generator().manual_seed(0)
        args = dict(
            means=torch.rand(1, 2, 3, generator=gen),
            scales=0.2 + 0.3 * torch.rand(1, 2, 3, generator=gen),
            rotations=torch.randn(1, 2, 4, generator=gen),
            opacities=torch.rand(1, 2, generator=gen),
            features=torch.randn(1, 2, 3, generator=gen),
        )
        args = {k: v.to(dtype) for k, v in args.items()}
        for name, fn in change.items():
            args[name] = fn(args[name].clone())
        return args

    return make


def set_at(index: tuple, value: float) -> Callable[[torch.Tensor], torch.Tensor]:
    def fn(t: torch.Tensor) -> torch.Tensor:
        t[index] = value
        return t

    return fn


def qkv(shape=(1, 2, 5, 4), dtype=torch.float32) -> Callable[[Path], tuple]:
    return lambda _tmp_path: tuple(torch.ones(shape).to(dtype) for _ in range(3))


# ================================================================ runners: the operation under test
def load_occ_gt(path: str) -> dict:
    from lags.datasets.transforms import LaGSLoadOccPanopticGT

    return LaGSLoadOccPanopticGT(grid_shape=GRID)(dict(occ_path=path, token='tok'))


def build_dataset(ann_file: str) -> Any:
    from mmdet3d.registry import DATASETS

    return DATASETS.build(dict(type='Occ3DPanopticNuScenesDataset', ann_file=ann_file, pipeline=[]))


def load_images(results: dict) -> dict:
    from lags.datasets.transforms import LaGSLoadMultiViewImages

    return LaGSLoadMultiViewImages(camera_names=('CAM_FRONT',))(results)


def load_pred(path: str) -> tuple:
    from lags.evaluation.functional.prediction_io import load_prediction

    return load_prediction(path, GRID, layout='ours')


def load_ckpt(path: str) -> Any:
    from mmengine.runner import load_checkpoint

    import lags.engine  # noqa: F401  (registers the project's checkpoint loader)

    return load_checkpoint(torch.nn.Linear(64, 64), path, map_location='cpu')


def load_ckpt_strictly(path: str) -> Any:
    """The fit check of LaGSRunner.load_checkpoint (load_from, tools/test.py) for a Linear(64, 64)."""
    from lags.engine.checkpoint import (
        checkpoint_fit,
        checkpoint_state_dict,
        enforce_checkpoint_fit,
        load_local_checkpoint,
        partial_load_policy,
    )

    state = checkpoint_state_dict(load_local_checkpoint(path, map_location='cpu'), path)
    fit = checkpoint_fit(torch.nn.Linear(64, 64).state_dict(), state)
    return enforce_checkpoint_fit(fit, partial_load_policy(None), path)


def build_pipeline_of_config(path: str) -> Any:
    from mmengine.dataset import Compose

    import lags  # noqa: F401  (registers the transforms)

    return Compose(Config.fromfile(path).pipeline)


def splat(args: dict) -> Any:
    from lags.ops import gaussian_splat

    return gaussian_splat(**args, grid_min=(0.0, 0.0, 0.0), voxel_size=(0.25,) * 3, grid_shape=(4, 4, 4))


def attend(qkv_: tuple) -> Any:
    from lags.ops import sliding_window_attention

    return sliding_window_attention(*qkv_, 3)


def serialize_with(**kwargs) -> Callable[[Any], Any]:
    def run(coords: torch.Tensor) -> Any:
        from lags.ops import serialize

        return serialize(coords, **kwargs)

    return run


def coords(dtype=torch.int64) -> Callable[[Path], torch.Tensor]:
    return lambda _tmp_path: torch.zeros(5, 3, dtype=dtype)


# ================================================================ the sweep
# HOW TO ADD A CASE: append one line
#     Case('<what the operator did>', <maker: tmp_path -> bad input>, <runner: bad input -> ...>,
#          expects=(<exception type>, '<text the message must contain>', ...)),
# reusing the makers / runners above (or adding a small one there). Put file names, keys, dtypes and
# values the user must see into ``expects``; the test fails if any is missing from the message.
MIN_SCALE_32 = '1e-06'  # lags.ops.gaussian_splat.MIN_SCALE[torch.float32], as the message prints it
NAN, INF = float('nan'), float('inf')
CASES = [
    # --- training data: labels (LaGSLoadOccPanopticGT)
    Case('corrupt labels.npz in training', text_file('labels.npz'), load_occ_gt, expects=(ValueError, 'labels.npz', 'not a readable .npz')),
    Case('truncated labels.npz in training', truncated(labels()), load_occ_gt, expects=(ValueError, 'labels.npz', 'not a readable .npz')),
    Case('labels.npz with a damaged key', damaged_key(labels(), 'semantics'), load_occ_gt, expects=(ValueError, 'labels.npz', "'semantics'")),
    Case('labels.npz without instances', labels(instances=None), load_occ_gt, expects=(KeyError, 'labels.npz', 'instances')),
    Case('labels.npz of the wrong shape', labels(semantics=np.zeros((4, 3, 3), np.uint8)), load_occ_gt, expects=(ValueError, 'labels.npz', 'semantics', '(4, 3, 3)')),
    Case('deleted labels.npz', missing('labels.npz'), load_occ_gt, expects=(FileNotFoundError, 'labels.npz')),
    # --- info files (dataset classes)
    Case('info file that is not a pickle', text_file('infos_train.pkl'), build_dataset, expects=(ValueError, 'infos_train.pkl', 'not a readable pickle')),
    Case('truncated info file', truncated(info_file), build_dataset, expects=(ValueError, 'infos_train.pkl', 'not a readable pickle')),
    Case('empty info file', text_file('infos_train.pkl', b''), build_dataset, expects=(ValueError, 'infos_train.pkl')),
    Case('missing info file', missing('infos_train.pkl'), build_dataset, expects=(FileNotFoundError, 'infos_train.pkl')),
    # --- images (LaGSLoadMultiViewImages)
    Case('deleted image', image_sample(missing('CAM_FRONT.jpg')), load_images, expects=(FileNotFoundError, 'CAM_FRONT.jpg')),
    Case('image that is not an image', image_sample(text_file('CAM_FRONT.jpg')), load_images, expects=(OSError, 'CAM_FRONT.jpg', 'decode')),
    Case('empty image file', image_sample(text_file('CAM_FRONT.jpg', b'')), load_images, expects=(OSError, 'CAM_FRONT.jpg')),
    # --- prediction files (offline evaluation)
    Case('missing prediction file', missing('pred.npz'), load_pred, expects=(ValueError, 'pred.npz', 'missing')),
    Case('truncated prediction file', truncated(prediction()), load_pred, expects=(ValueError, 'pred.npz')),
    Case('prediction of the wrong shape', prediction(pano_sem=np.zeros((4, 3, 3), np.uint8)), load_pred, expects=(ValueError, 'pred.npz', 'pano_sem', '(4, 3, 3)')),
    # --- checkpoints and configs
    Case('truncated checkpoint given to load', truncated(checkpoint), load_ckpt, expects=(RuntimeError, 'epoch_1.pth')),
    Case('truncated checkpoint given to test.py', truncated(checkpoint), load_ckpt_strictly, expects=(RuntimeError, 'epoch_1.pth', 'cannot be read')),
    Case('checkpoint of another model size', checkpoint_of(lambda: torch.nn.Linear(64, 32).state_dict()), load_ckpt_strictly, expects=(RuntimeError, 'epoch_1.pth', 'weight: checkpoint (32, 64) vs model (64, 64)', 'bias: checkpoint (32,) vs model (64,)')),
    Case('checkpoint lacking a module (stage 1 for stage 2)', checkpoint_of(lambda: dict(weight=torch.zeros(64, 64))), load_ckpt_strictly, expects=(RuntimeError, 'epoch_1.pth', 'missing keys', 'bias', '--allow-partial-load')),
    Case('checkpoint with extra keys', checkpoint_of(lambda: {**torch.nn.Linear(64, 64).state_dict(), 'refiner.w': torch.zeros(1)}), load_ckpt_strictly, expects=(RuntimeError, 'epoch_1.pth', 'unexpected keys', 'refiner.w')),
    Case('checkpoint holding no state dict', checkpoint_of(lambda: 'not weights'), load_ckpt_strictly, expects=(RuntimeError, 'epoch_1.pth', 'no state dict')),
    Case('typo in a module type of a config', config_file("pipeline = [dict(type='LaGSLoadOccPanopticGTT')]"), build_pipeline_of_config, expects=(KeyError, 'LaGSLoadOccPanopticGTT')),
    # --- op inputs: gaussian_splat
    Case('NaN in splat features', splat_args(features=set_at((0, 1, 2), NAN)), splat, expects=(ValueError, 'features', 'torch.float32', 'index (0, 1, 2)')),
    Case('inf in splat features', splat_args(features=set_at((0, 0, 0), INF)), splat, expects=(ValueError, 'features', 'NaN or inf')),
    Case('huge splat opacity', splat_args(opacities=set_at((0, 1), 1e6)), splat, expects=(ValueError, 'opacities', '[0, 1]', 'torch.float32', '1e+06')),
    Case('NaN splat opacity', splat_args(opacities=set_at((0, 0), NAN)), splat, expects=(ValueError, 'opacities', 'nan')),
    Case('splat scale below float32 minimum', splat_args(scales=set_at((0, 0, 1), 1e-8)), splat, expects=(ValueError, 'scales', 'torch.float32', 'min 1e-08', f'>= {MIN_SCALE_32} m')),
    Case('splat scale below minimum in bf16', splat_args(torch.bfloat16, scales=set_at((0, 0, 1), 1e-9)), splat, expects=(ValueError, 'scales', 'torch.bfloat16', 'torch.float32')),
    Case('splat scale below float64 minimum', splat_args(torch.float64, scales=set_at((0, 0, 1), 1e-60)), splat, expects=(ValueError, 'scales', 'torch.float64', 'min 1e-60', '>= 1e-51 m')),
    Case('zero splat scale', splat_args(scales=set_at((0, 1, 0), 0.0)), splat, expects=(ValueError, 'scales', 'min 0')),
    Case('NaN in splat means', splat_args(means=set_at((0, 0, 0), NAN)), splat, expects=(ValueError, 'means', 'NaN or inf')),
    # --- op inputs: sliding_window_attention, serialize
    Case('integer attention inputs', qkv(dtype=torch.int64), attend, expects=(TypeError, 'torch.int64')),
    Case('empty attention feature dim', qkv((1, 2, 5, 0)), attend, expects=(ValueError, 'feature dim', '(1, 2, 5, 0)')),
    Case('float coordinates to serialize', coords(torch.float32), serialize_with(), expects=(TypeError, 'torch.float32')),
    Case('serialize depth out of range', coords(), serialize_with(depth=40), expects=(ValueError, 'depth', '40')),
    # --- frame identity, offline evaluation, prediction layouts (makers / runners: tests/evaluation/faults.py)
    Case('frame updated twice in STQAccumulator', ev.accumulator_holding_a_frame, ev.update_again, expects=(ValueError, "frame 0 of sequence 's'", "'t0'", 'already added')),
    Case('merge of accumulators sharing a frame', ev.two_accumulators_holding_a_frame, ev.merge, expects=(ValueError, 'cannot merge', "frame 0 of sequence 's'", "'t0'")),
    Case('frame scored twice by the metric', ev.metric_that_scored_a_frame_twice, ev.evaluate_metric, expects=(ValueError, "frame 0 (token 't0') of scene 's'", 'scored twice')),
    Case('info file listing a frame 4 times in eval_predictions', ev.split_listing_a_frame_4_times, ev.eval_predictions, expects=(ValueError, 'infos_val.pkl', "frame 0 (token 't0') of scene 's' 4 times")),
    Case('corrupt labels.npz in eval_predictions', ev.split_with_corrupt_labels, ev.eval_predictions, expects=(ValueError, 'labels.npz', 'not a readable .npz')),
    Case('info file that is not a pickle in eval_predictions', ev.split_with_info_file(text_file('infos_val.pkl')), ev.eval_predictions, expects=(ValueError, 'infos_val.pkl', 'cannot be read')),
    Case('transposed prediction with X == Y and a marker', ev.transposed_prediction_with_marker, ev.load_pred_as('ours'), expects=(ValueError, 'pred.npz', "'YXZ'", "layout 'ours'")),
    Case('release-layout prediction read as ours', ev.release_prediction, ev.load_pred_as('ours'), expects=(ValueError, 'pred.npz', "layout 'ours'", '(2, 3, 3)', '(3, 3, 2)')),
    Case('our cube prediction read as the release layout', ev.cube_prediction_of_ours, ev.load_pred_as('official', (2, 2, 2)), expects=(ValueError, 'pred.npz', "'XYZ'", "layout 'official'")),
    # --- issue 25: the converter (makers / runners: tests/reliability/surfaces.py; each runner checks nothing was written)
    Case('NaN tensor in a released checkpoint (no --config)', sf.tiny_release(**{'img_backbone.conv1.weight': sf.nan_at((4, 3, 1, 1), (2, 1, 0, 0))}), sf.convert, expects=(SystemExit, 'release.ckpt', 'img_backbone.conv1.weight (4, 3, 1, 1): 1 NaN', 'NaN or inf')),
    Case('inf tensor in a released checkpoint (--config)', sf.with_args(sf.tiny_release(**{'voxel_predictor.2.weight': torch.full((18, 4, 1, 1, 1), float('inf'))}), '--config', sf.PAPER_R50_S1), sf.convert, expects=(SystemExit, 'release.ckpt', 'voxel_predictor.2.weight', '0 NaN, 72 inf')),
    Case('released checkpoint missing a key (no --config)', sf.full_release('missing'), sf.convert, expects=(SystemExit, 'lags-2s_r50_8xb1-12e_occ3d-nus-panoptic-stage1.py', 'missing', sf.VICTIM_OURS)),
    Case('released checkpoint with a wrong-shaped tensor (no --config)', sf.full_release('shape'), sf.convert, expects=(SystemExit, 'lags-2s_r50_8xb1-12e_occ3d-nus-panoptic-stage1.py', 'shape mismatch', sf.VICTIM_OURS)),
    Case('converter output path is a folder', sf.output_at(sf.tiny_release(**{'img_backbone.conv1.weight': sf.nan_at((4, 3, 1, 1), (0, 0, 0, 0))}), 'folder'), sf.convert, expects=(SystemExit, 'out_dir', 'is a folder')),
    Case('converter output path under a file', sf.output_at(sf.tiny_release(), 'under_a_file'), sf.convert, expects=(SystemExit, 'a_file', 'is a file, not a folder')),
    Case('converter --cfg-options without --config', sf.with_args(sf.tiny_release(), '--cfg-options', 'model.x=1'), sf.convert, expects=(SystemExit, '--cfg-options', 'without --config they would be ignored')),
    # --- issue 25: tools/track_offline.py
    Case('negative ids in a layout-ours prediction (track_offline)', sf.negative_ids, sf.track_offline, expects=(ValueError, 't0.npz', 'negative ids [-3]', "layout 'ours'", 'with 0')),
    Case('prediction of the wrong grid in track_offline', sf.wrong_grid_prediction, sf.track_offline, expects=(ValueError, 't0.npz', "layout 'ours'", '(4, 3, 3)', '(4, 3, 2)')),
    Case('garbage info file in track_offline', sf.track_split(info_bytes=b'not a pickle'), sf.track_offline, expects=(ValueError, 'infos_val.pkl', 'cannot be read')),
    Case('info without frame_idx in track_offline', sf.info_without_frame_idx, sf.track_offline, expects=(KeyError, 'infos_val.pkl', 'info 0 (t0)', "['frame_idx']")),
    Case('frame listed twice in track_offline', sf.frame_listed_twice, sf.track_offline, expects=(ValueError, 'infos_val.pkl', "frame 0 (token 't0') of scene 's' 2 times")),
    # --- issue 25: tools/infer.py, tools/visualize_rerun.py
    Case('infer.py into a folder holding an older run', sf.infer_args(out='used'), sf.infer, expects=(SystemExit, '--out', 'not empty', 'old_token.npz', '--overwrite')),
    Case('infer.py --max-frames -1', sf.infer_args('--max-frames', '-1'), sf.infer, expects=(SystemExit, '--max-frames -1', 'positive number of frames', 'leave --max-frames out')),
    Case('infer.py on an empty data_list', sf.infer_args(info='empty'), sf.infer, expects=(SystemExit, 'infos.pkl', 'empty data_list')),
    Case('infer.py on a pickle without data_list', sf.infer_args(info='no_data_list'), sf.infer, expects=(SystemExit, 'infos.pkl', 'holds no data_list', "['infos', 'metainfo']")),
    Case('visualize_rerun.py --frames -1', sf.rerun_args('--frames', '-1'), sf.visualize_rerun, expects=(SystemExit, '--frames -1', 'positive number of frames')),
    Case('info_file_frames with limit -1', sf.info_file, sf.info_frames_with_limit(-1), expects=(ValueError, 'limit', '-1')),
    # --- issue 25: config overrides and component arguments (train.py / test.py / the inferencer)
    Case('--cfg-options key typo (load_fromm)', sf.train_args('load_fromm=x.pth'), sf.train, expects=(SystemExit, 'load_fromm', 'would be ignored', 'did you mean load_from')),
    Case('--cfg-options of a consumed base variable (embed_dims)', sf.train_args('embed_dims=32'), sf.train, expects=(SystemExit, "'embed_dims' is a variable", 'change nothing', 'model.encoder.embed_dims')),
    Case('--cfg-options nested key typo', sf.train_args('train_dataloader.dataset.data_rot=x'), sf.train, expects=(SystemExit, 'train_dataloader.dataset', "no argument 'data_rot'", 'did you mean data_root')),
    Case('--cfg-options hook argument typo', sf.train_args('default_hooks.checkpoint.save_optimizr=False'), sf.train, expects=(SystemExit, 'default_hooks.checkpoint', 'CheckpointHook', "'save_optimizr'", 'save_optimizer')),
    Case('hook argument typo in a config file', sf.train_args(config=sf.config_with_hook_typo), sf.train, expects=(SystemExit, 'my_config.py', 'CheckpointHook', "['save_optimizr']", 'save_optimizer')),
    Case('train_cfg.max_epochs=0', sf.train_args('train_cfg.max_epochs=0'), sf.train, expects=(SystemExit, 'train_cfg.max_epochs=0', 'positive integer')),
    Case('--cfg-options key typo in test.py', sf.testpy_args('load_fromm=x.pth'), sf.run_test, expects=(SystemExit, 'load_fromm', 'load_from')),
    Case('cfg_options typo given to LaGSInferencer', sf.inferencer_with(**{'model.decoder.num_layerz': 1}), sf.build_inferencer, expects=(ValueError, 'model.decoder', "'num_layerz'", 'num_layers')),
    # --- issue 25: online frames (LaGSInferencer.step's checks)
    Case("new_sequence='False' (a string)", sf.online_frame(new_sequence='False'), sf.validate_online_frame, expects=(FrameError, "frame['new_sequence']", "'False'")),
    Case('truncated JPEG in an online frame', sf.online_frame(sf.jpeg(keep=0.6)), sf.validate_online_frame, expects=(FrameError, 'CAM_FRONT.jpg', 'truncated JPEG')),
    Case('JPEG with a truncated header in an online frame', sf.online_frame(sf.jpeg(keep=20)), sf.validate_online_frame, expects=(FrameError, 'CAM_FRONT.jpg', 'cannot be read as an image')),
    Case('text file as an online camera image', sf.online_frame(text_file('CAM_FRONT.jpg')), sf.validate_online_frame, expects=(FrameError, 'CAM_FRONT.jpg', 'cannot be read as an image')),
]  # fmt: skip


@pytest.mark.parametrize('case', CASES, ids=[c.name for c in CASES])
def test_bad_input_gives_a_clear_error(case: Case, tmp_path: Path) -> None:
    err_type, *names = case.expects
    bad = case.make(tmp_path)
    with pytest.raises(err_type) as info:
        case.run(bad)
    message = str(info.value)
    absent = [n for n in names if n not in message]
    assert not absent, (
        f'{case.name}: the message does not name {absent}: {type(info.value).__name__}: {message}'
    )


def test_case_names_are_unique() -> None:
    names = [c.name for c in CASES]
    assert len(set(names)) == len(names), sorted(n for n in names if names.count(n) > 1)


# ================================================================ valid inputs on the same surfaces
# The refusals above must not change a run with valid inputs: same outputs, same ids.
def test_valid_track_offline_run_keeps_ids_and_dtype(tmp_path: Path) -> None:
    from lags.evaluation.functional import load_prediction, prediction_path

    pred_dir, out_dir, ann = sf._track_split(tmp_path)
    assert sf.track_offline((pred_dir, out_dir, ann)) == 2
    for index, token in enumerate(('t0', 't1')):
        sem, inst = load_prediction(prediction_path(out_dir, sf.SCENE, token), sf.GRID, layout='ours')
        _, given = load_prediction(prediction_path(pred_dir, sf.SCENE, token), sf.GRID, layout='ours')
        assert inst.dtype == given.dtype == np.int32  # the file's own type where the ids fit
        # perframe: a fresh id per instance and frame (1, then 2); voxels without an instance stay 0
        np.testing.assert_array_equal(inst, np.where(given > 0, index + 1, 0))


def test_track_offline_widens_uint8_ids_instead_of_wrapping(tmp_path: Path) -> None:
    """250 instances per frame in uint8 files: frame 1's fresh ids (251..500) must not wrap mod 256
    onto frame 0's (the 'AQ 6.93 instead of 7.17' of issue 25)."""
    from lags.evaluation.functional import load_prediction, prediction_path

    grid = (25, 10, 2)
    inst = np.zeros(grid, np.uint8)
    inst[:, :, 0] = (np.arange(250).reshape(25, 10) + 1).astype(np.uint8)
    frames = [dict(token=f't{i}', scene_token=sf.SCENE, frame_idx=i, ego2global=np.eye(4)) for i in range(2)]
    preds = {f['token']: (np.full(grid, 4, np.uint8), inst) for f in frames}
    pred_dir, out_dir, ann = sf._track_split(tmp_path, frames=frames, preds=preds)
    meta = pickle.loads(ann.read_bytes())
    meta['metainfo']['occ_range'] = [0, 0, 0, *grid]
    ann.write_bytes(pickle.dumps(meta))
    sf.track_offline((pred_dir, out_dir, ann))
    ids = [
        load_prediction(prediction_path(out_dir, sf.SCENE, t), grid, layout='ours')[1] for t in ('t0', 't1')
    ]
    assert ids[0].dtype == np.uint8 and ids[1].dtype == np.int64  # widened only where needed
    assert sorted(np.unique(ids[0][ids[0] > 0])) == list(range(1, 251))
    assert sorted(np.unique(ids[1][ids[1] > 0])) == list(range(251, 501))


def test_valid_overrides_merge_as_mmengine_does() -> None:
    from lags.apis.config_checks import merge_cfg_options

    options = {
        'load_from': 'x.pth',
        'experiment_name': 'e',
        'train_cfg.max_epochs': 1,
        'train_cfg.val_begin': 2,
        'param_scheduler.0.end': 1,
        'model.decoder.num_layers': 1,
        'train_dataloader.dataset.data_root': 'd/',
        'default_hooks.checkpoint.max_keep_ckpts': 2,
        'randomness.seed': 3,
        'model.encoder.streams.fine.sampler.test_seed': 0,  # a plain dict the encoder completes
    }
    ours = merge_cfg_options(Config.fromfile(sf.SMOKE_S1), options, sf.SMOKE_S1)
    theirs = Config.fromfile(sf.SMOKE_S1)
    theirs.merge_from_dict(options)
    assert ours.to_dict() == theirs.to_dict()


def test_valid_online_frame_flags_and_jpeg_pass(tmp_path: Path) -> None:
    from lags.apis.frames import sequence_flag

    for value, flag in (
        (None, False),
        (True, True),
        (False, False),
        (np.bool_(True), True),
        (0, False),
        (1, True),
    ):
        assert sequence_flag({'new_sequence': value}) is flag
    assert sequence_flag({}) is False
    _, size = sf.validate_online_frame(sf.online_frame(new_sequence=True)(tmp_path))
    assert size == (64, 64)


def test_valid_release_converts_without_config_and_names_the_check(tmp_path: Path, capsys) -> None:
    src, dst = sf.full_release('none')(tmp_path)
    meta = sf.convert([src, dst])
    assert meta['checked_config'] == sf.PAPER_R50_S1
    assert f'keys and shapes fit the paper config {sf.PAPER_R50_S1}' in capsys.readouterr().out
    saved = torch.load(dst, weights_only=False)
    assert saved['meta']['checked_config'] == sf.PAPER_R50_S1 and saved['meta']['variant'] == sf.SMALLEST
