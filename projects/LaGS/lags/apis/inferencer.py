"""``LaGSInferencer``: LaGS inference for scripts and for a robot's loop (online, frame by frame).

Built on mmengine's ``BaseInferencer`` in the manner of mmdet3d's inferencers (a config path,
``Config`` or dict, optional checkpoint, device; ``__call__`` over inputs with
``return_datasamples`` and ``out_dir``), plus :meth:`LaGSInferencer.step` for online use.

The inferencer reads, never patches: a frame runs the model's data preprocessor and ``predict``
(what ``test_step`` runs, so a frame gives the same numbers as ``tools/test.py`` does), and every
output is read from the returned data sample: ``pred_pano_sem`` / ``pred_pano_inst``,
``pred_track_instances`` (the track table, for the runtime tracker, an association baseline or a
single-frame model alike) and, on request (``predict(return_gaussians=True)``), ``pred_gaussians``
and ``pred_occupancy``.

State per inferencer: the tracker's state (``model.tracker.get_state()``; an SGE model's
``model.sequence_state.get_state()``, its Gaussian memory and tracker) and the torch
random-number state are saved after every successful step and put back (``set_state``) before the
next one, so two inferencers never share a sequence, even over one model object; the model's
tracker is left as it was found. The random state matters: at test time the encoder's
``VoxelToGaussianSampler`` (``test_mode='multinomial'``, the paper's) draws its Gaussians from
torch's global generator, so a frame's output depends on the draws before it. Each inferencer owns
one stream, seeded once (``seed``), like ``tools/test.py``'s run over the same frames seeded with
the same value just before its first frame. A frame that fails (refused by the checks or raising in
the model) leaves the saved state as it was.
"""

from __future__ import annotations

import copy
import logging
import os.path as osp
import time
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
import torch
from mmengine.config import Config, ConfigDict
from mmengine.dataset import Compose, pseudo_collate
from mmengine.infer import BaseInferencer
from mmengine.logging import print_log
from mmengine.registry import init_default_scope
from torch import nn

from ..engine.checkpoint import (
    checkpoint_fit,
    checkpoint_state_dict,
    enforce_checkpoint_fit,
    load_local_checkpoint,
    partial_load_policy,
)
from ..evaluation.functional.prediction_io import prediction_path, save_prediction
from ..models.utils.sample_meta import grid_pose
from ..structures.predictions import GAUSSIAN_FIELDS
from .frames import FrameError, frame_from_info, sequence_flag, validate_frame

#: Default time gap (s) above which a frame starts a new sequence: four nuScenes keyframe intervals
#: (0.5 s); a longer gap (a dropped stream, a restart) makes the propagated tracks meaningless.
DEFAULT_MAX_TIME_GAP_S = 2.0
#: Pipeline steps that need LiDAR points or ground truth; online frames have neither.
OFFLINE_ONLY_TRANSFORMS = (
    'LoadPointsFromFile',
    'LaGSPointsToDepth',
    'LaGSLoadOccPanopticGT',
    'LaGSBuildInstanceLabels',
)
#: The image loader of the dataset pipelines and its online replacement (arrays or paths).
IMAGE_LOADER, ONLINE_IMAGE_LOADER = 'LaGSLoadMultiViewImages', 'LaGSLoadFrameImages'
#: Pipeline steps that resize the images (then any rig size is accepted).
RESIZING_TRANSFORMS = ('LaGSImageAug',)
#: Revise keys of checkpoints saved under DDP (mmengine's default).
REVISE_KEYS = ((r'^module\.', ''),)


def _pipeline_cfg(cfg: Config) -> list:
    """The test pipeline of a config: ``test_dataloader.dataset.pipeline``, else ``test_pipeline``."""
    try:
        pipeline = cfg.test_dataloader.dataset.pipeline
    except AttributeError:
        pipeline = cfg.get('test_pipeline')
    if not pipeline:
        raise ValueError('the config has no test_dataloader.dataset.pipeline nor test_pipeline')
    return copy.deepcopy(list(pipeline))


def _is_info(entry: Any) -> bool:
    """An mmdet3d info entry (``images[cam]`` a dict with ``img_path``) rather than a frame."""
    images = entry.get('images') if isinstance(entry, Mapping) else None
    first = next(iter(images.values()), None) if isinstance(images, Mapping) else None
    return isinstance(first, Mapping) and 'img_path' in first


def _tensor_np(value: torch.Tensor) -> np.ndarray:
    return value.detach().float().cpu().numpy() if value.is_floating_point() else value.detach().cpu().numpy()


class LaGSInferencer(BaseInferencer):
    """LaGS inference, offline (``__call__``) and online (:meth:`step`).

    Args:
        model: a config path, ``Config`` / dict, or a built LaGS model with ``.cfg`` (e.g. another
            inferencer's ``model``: the weights are shared, the tracker state is not).
        weights: checkpoint path; it must fit the model exactly (None: the config's fresh weights,
            with a warning: the outputs are then meaningless).
        device: ``'cpu'`` or ``'cuda[:i]'``.
        max_time_gap: seconds; a frame further than this after the previous one starts a new sequence.
        image_size: (H, W) every camera image must have; None: the network input size when the
            pipeline does not resize, else any size equal over the cameras and over a sequence.
        cfg_options: overrides merged into the config (mmengine ``merge_from_dict``) after
            ``lags.apis.config_checks.check_cfg_options`` (a key that would be ignored is refused).
        seed: seed of this inferencer's random stream (the test-time Gaussian sampling); None: the
            global torch state at construction.
        show_progress: progress bar in ``__call__``.

    Output of a frame (:meth:`step`; ``__call__`` gives a list of them under ``'predictions'``):

    - ``pano_sem`` (X, Y, Z) int64 class per voxel, ``pano_inst`` (X, Y, Z) int64 track id (0: none);
    - ``tracks``: ``id`` (K,) int64, ``label`` (K,) int64 class, ``score`` (K,) float32,
      ``box`` (K, 7) [x, y, z, l, w, h, yaw] (metres, radians; grid frame, ``grid_frame``),
      ``velocity`` (K, 2) m/s;
    - ``gaussians`` (``return_gaussians=True``): ``means`` (G, 3) m, ``scales`` (G, 3) m,
      ``rotations`` (G, 4) quaternions (w, x, y, z), ``opacities`` (G,), ``features`` (G, C),
      ``semantic_logits`` (G, K'), ``stream_sizes`` / ``stream_names``;
    - ``token``, ``scene``, ``timestamp``, ``sequence_start`` (bool), ``grid_frame``,
      ``grid2global`` (4, 4), ``latency_s`` (model time of the frame, s);
    - ``data_sample`` (``return_datasamples=True``): the model's ``Det3DDataSample``.
    """

    preprocess_kwargs: set = set()
    forward_kwargs: set = {'return_gaussians'}
    visualize_kwargs: set = set()
    postprocess_kwargs: set = {'out_dir'}

    def __init__(
        self,
        model: str | Config | ConfigDict | dict | nn.Module,
        weights: str | None = None,
        device: str = 'cpu',
        *,
        max_time_gap: float = DEFAULT_MAX_TIME_GAP_S,
        image_size: tuple[int, int] | None = None,
        cfg_options: dict | None = None,
        seed: int | None = 0,
        show_progress: bool = False,
    ) -> None:
        import lags  # noqa: F401  (registers the model and transforms)

        init_default_scope('mmdet3d')
        if not max_time_gap > 0:
            raise ValueError(f'max_time_gap must be > 0 seconds, got {max_time_gap}')
        self.max_time_gap = float(max_time_gap)
        self._given_model = model if isinstance(model, nn.Module) else None
        if self._given_model is not None:
            if not hasattr(model, 'cfg'):
                raise ValueError('a built model passed to LaGSInferencer needs its config as model.cfg')
            if cfg_options:
                raise ValueError('cfg_options cannot change a built model; pass its config instead')
            model = model.cfg
        elif isinstance(model, str):
            if not osp.isfile(model):
                raise FileNotFoundError(f'config file {model!r} does not exist')
            model = Config.fromfile(model)
        else:
            model = (
                Config(copy.deepcopy(dict(model))) if not isinstance(model, Config) else copy.deepcopy(model)
            )
        if cfg_options:
            from .config_checks import merge_cfg_options

            source = self._given_model is None and isinstance(model, Config) and model.filename
            merge_cfg_options(model, cfg_options, source or 'the config')
        self.fresh_weights = weights is None and self._given_model is None
        super().__init__(model, weights, device, scope='mmdet3d', show_progress=show_progress)
        self.device = torch.device(device)
        self._image_size = tuple(image_size) if image_size is not None else self._network_size()
        _check_tracker(self._tracker)
        #: The tracker state of this inferencer's sequence (``get_state()``; None: no tracker).
        self._state: dict | None = self._fresh_state()
        self._prev_timestamp: float | None = None
        self._seq_image_size: tuple[int, int] | None = None
        self._frames_done = 0
        self._rng = self._seeded_rng(seed)

    # ------------------------------------------------------------------ random stream
    def _cuda_index(self) -> int | None:
        return (self.device.index or 0) if self.device.type == 'cuda' else None

    def _get_rng(self) -> tuple:
        cuda = self._cuda_index()
        return torch.get_rng_state(), None if cuda is None else torch.cuda.get_rng_state(cuda)

    def _set_rng(self, state: tuple) -> None:
        torch.set_rng_state(state[0])
        if state[1] is not None:
            torch.cuda.set_rng_state(state[1], self._cuda_index())

    def _seeded_rng(self, seed: int | None) -> tuple:
        """The random state this inferencer starts from; the global state is left as it was."""
        if seed is None:
            return self._get_rng()
        outside = self._get_rng()
        torch.manual_seed(seed)  # seeds CPU and every CUDA device, as mmengine's set_random_seed
        mine = self._get_rng()
        self._set_rng(outside)
        return mine

    # ------------------------------------------------------------------ BaseInferencer parts
    def _init_model(self, cfg: Config, weights: str | None, device: str = 'cpu') -> nn.Module:
        if self._given_model is not None:
            return self._given_model
        from mmdet3d.registry import MODELS

        model = MODELS.build(cfg.model)
        model.cfg = cfg
        if weights is None:
            print_log(
                'LaGSInferencer: no checkpoint given, running the FRESH (untrained) weights of the config; '
                'the predictions are meaningless except for timing and plumbing',
                logger='current',
                level=logging.WARNING,
            )
        else:
            state = checkpoint_state_dict(
                load_local_checkpoint(weights, map_location='cpu'), weights, REVISE_KEYS
            )
            enforce_checkpoint_fit(
                checkpoint_fit(model.state_dict(), state), partial_load_policy(None), weights
            )
            model.load_state_dict(state, strict=True)
        return model.to(device).eval()

    def _init_pipeline(self, cfg: Config) -> Compose:
        steps = []
        for step in _pipeline_cfg(cfg):
            kind = step.get('type')
            if kind in OFFLINE_ONLY_TRANSFORMS:
                continue
            if kind == IMAGE_LOADER:
                step = dict(step, type=ONLINE_IMAGE_LOADER)
            steps.append(step)
        loaders = [s for s in steps if s.get('type') == ONLINE_IMAGE_LOADER]
        if len(loaders) != 1:
            raise ValueError(f'the test pipeline must load images with one {IMAGE_LOADER}, got {steps}')
        self.camera_names: tuple[str, ...] = tuple(loaders[0].get('camera_names', ()))
        if not self.camera_names:
            from ..datasets.transforms.loading_images import NUSCENES_CAMERA_NAMES

            self.camera_names = NUSCENES_CAMERA_NAMES
        self._resizes = any(s.get('type') in RESIZING_TRANSFORMS for s in steps)
        return Compose(steps)

    def _init_collate(self, cfg: Config):
        return pseudo_collate

    def _init_visualizer(self, cfg: Config):
        return None  # pictures: tools/render_gaussians.py, tools/visualize_rerun.py

    def _network_size(self) -> tuple[int, int] | None:
        """(H, W) the images must have when the pipeline does not resize (the config's ``image_size``)."""
        if self._resizes:
            return None
        size = self.cfg.get('image_size')
        return tuple(int(v) for v in size) if size is not None else None

    # ------------------------------------------------------------------ state
    @property
    def _tracker(self):
        """What the model carries between frames: its ``sequence_state`` (SGE: the Gaussian memory and
        the tracker), else its stateful tracker (``LaGSTracking`` / ``LaGSAssociationTracker``; None:
        ``LaGS``)."""
        state = getattr(self.model, 'sequence_state', None)
        return state if state is not None else getattr(self.model, 'tracker', None)

    def _fresh_state(self) -> dict | None:
        """The state of a reset tracker (a new sequence); the model's tracker is left as it was."""
        tracker = self._tracker
        if tracker is None:
            return None
        outside = tracker.get_state()
        tracker.reset()
        fresh = tracker.get_state()
        tracker.set_state(outside)
        return fresh

    def reset(self) -> None:
        """Forgets the sequence: the next frame starts a new one (fresh track ids)."""
        self._state = self._fresh_state()
        self._prev_timestamp = None
        self._seq_image_size = None

    def _sequence_start(self, frame: Mapping, timestamp: float) -> bool:
        if sequence_flag(frame) or self._prev_timestamp is None:
            return True
        if timestamp < self._prev_timestamp:
            raise FrameError(
                f"frame['timestamp'] {timestamp} s is before the previous frame's "
                f'({self._prev_timestamp} s): '
                'frames must come in time order; pass new_sequence=True to start a new sequence'
            )
        if timestamp - self._prev_timestamp > self.max_time_gap:
            print_log(
                f'LaGSInferencer: {timestamp - self._prev_timestamp:.3f} s since the previous frame exceeds '
                f'max_time_gap={self.max_time_gap} s: starting a new sequence',
                logger='current',
                level=logging.WARNING,
            )
            return True
        return False

    # ------------------------------------------------------------------ online
    @torch.no_grad()
    def step(self, frame: Mapping, return_gaussians: bool = False, return_datasamples: bool = False) -> dict:
        """Runs one frame and advances the sequence (see the class docstring for the output).

        Args:
            frame: see :mod:`lags.apis.frames` (images, intrinsics, camera-to-ego and LiDAR-to-ego
                extrinsics, ego-to-global pose, timestamp (s), optional ``new_sequence``).
            return_gaussians: also return the encoder's Gaussians (numpy, batch item 0).
            return_datasamples: also return the model's data sample.

        Raises:
            FrameError: the frame is refused (message names the key / camera / value); the state
                (tracks, ids, previous timestamp) is unchanged.
        """
        explicit_new = sequence_flag(frame) if isinstance(frame, Mapping) else False
        seq_size = None if explicit_new else self._seq_image_size
        info, size = validate_frame(frame, self.camera_names, self._image_size or seq_size)
        start = self._sequence_start(frame, info['timestamp'])
        info['sequence_start'] = start
        try:
            data = self.pipeline(info)
        except OSError as exc:  # an image file the decoder refuses: the loader's message names it
            raise FrameError(str(exc)) from exc
        tracker = self._tracker
        # set_state copies the saved state in: a frame that fails half-way leaves self._state as it
        # was, and the model's tracker goes back to what it held before.
        outside = None if tracker is None else tracker.get_state()
        if tracker is not None:
            tracker.set_state(self._state)
        outside_rng = self._get_rng()
        self._set_rng(self._rng)
        t0 = time.perf_counter()
        try:
            # test_step's two parts, with the Gaussians asked of predict
            batch = self.model.data_preprocessor(pseudo_collate([data]), False)
            (sample,) = self.model(**batch, mode='predict', return_gaussians=return_gaussians)
        except Exception:
            self._set_rng(outside_rng)
            if tracker is not None:
                tracker.set_state(outside)
            raise
        latency = time.perf_counter() - t0
        self._rng = self._get_rng()
        self._set_rng(outside_rng)
        if tracker is not None:
            self._state = tracker.get_state()
            tracker.set_state(outside)
        self._prev_timestamp = info['timestamp']
        self._seq_image_size = size
        self._frames_done += 1
        out = dict(
            pano_sem=sample.pred_pano_sem.numpy(),
            pano_inst=sample.pred_pano_inst.numpy(),
            tracks=_track_table(sample),
            token=info['token'],
            scene=info['scene_token'],
            timestamp=info['timestamp'],
            sequence_start=start,
            grid_frame=sample.metainfo.get('grid_frame'),
            grid2global=grid_pose(sample).numpy(),
            latency_s=latency,
        )
        if return_gaussians:
            out['gaussians'] = _gaussians(sample)
        if return_datasamples:
            out['data_sample'] = sample
        return out

    # ------------------------------------------------------------------ offline
    def _inputs_to_list(self, inputs: Any) -> list:
        """A frame, a list of frames / info entries, or an info file (``.pkl``) -> frames in order."""
        if isinstance(inputs, str):
            return info_file_frames(inputs)
        if isinstance(inputs, Mapping):
            inputs = [inputs]
        return [frame_from_info(f) if _is_info(f) else f for f in inputs]

    def preprocess(self, inputs: list, batch_size: int = 1, **kwargs) -> Iterable:
        return iter(inputs)  # one frame at a time, validated and loaded by step()

    def forward(self, inputs: Mapping, return_gaussians: bool = False, **kwargs) -> list:
        return [self.step(inputs, return_gaussians=return_gaussians, return_datasamples=True)]

    def visualize(self, inputs: list, preds: Any, **kwargs) -> list:
        return []

    def postprocess(
        self, preds: list, visualization: list, return_datasamples: bool = False, out_dir: str = '', **kwargs
    ) -> dict:
        """Writes ``<out_dir>/<scene>/<token>.npz`` (layout ``'ours'``) when ``out_dir`` is given."""
        for pred in preds:
            if out_dir:
                save_prediction(
                    prediction_path(out_dir, pred['scene'], pred['token']),
                    pred['pano_sem'],
                    pred['pano_inst'],
                )
            if not return_datasamples:
                pred.pop('data_sample', None)
        return dict(predictions=preds, visualization=visualization)

    def __call__(self, inputs: Any, return_datasamples: bool = False, batch_size: int = 1, **kwargs) -> dict:
        """Runs frames in order (see :meth:`_inputs_to_list`); kwargs: ``return_gaussians``, ``out_dir``."""
        if batch_size != 1:
            raise ValueError(f'tracking inference runs one frame at a time, got batch_size={batch_size}')
        return super().__call__(inputs, return_datasamples=return_datasamples, batch_size=1, **kwargs)


def _check_tracker(tracker: Any) -> None:
    """The inferencer keeps one sequence per inferencer through the tracker's state protocol."""
    missing = [m for m in ('reset', 'get_state', 'set_state') if not callable(getattr(tracker, m, None))]
    if tracker is not None and missing:
        raise TypeError(
            f'model.tracker {type(tracker).__name__} lacks {missing}: LaGSInferencer needs '
            'reset() / get_state() / set_state(state) (lags.structures.tracker_state.TrackerStateMixin)'
        )


def _track_table(sample: Any) -> dict[str, np.ndarray]:
    """The frame's tracks from ``sample.pred_track_instances`` (written by ``LaGS.predict``)."""
    if 'pred_track_instances' not in sample:
        raise KeyError(
            'the model wrote no pred_track_instances into the data sample; LaGSInferencer serves '
            'models whose predict() reports its tracks there (lags.models.detectors: LaGS, LaGSTracking, '
            'LaGSAssociationTracker)'
        )
    tracks = sample.pred_track_instances
    boxes = _tensor_np(tracks.boxes).astype(np.float32)
    return dict(
        id=_tensor_np(tracks.ids).astype(np.int64),
        label=_tensor_np(tracks.labels).astype(np.int64),
        score=_tensor_np(tracks.scores).astype(np.float32),
        box=boxes[:, :7],
        velocity=boxes[:, 7:9],
    )


def _gaussians(sample: Any) -> dict | None:
    """The frame's Gaussians from ``sample.pred_gaussians`` (None: the encoder has none)."""
    if 'pred_gaussians' not in sample:
        return None
    gauss = sample.pred_gaussians
    out = {key: _tensor_np(getattr(gauss, key)) for key in GAUSSIAN_FIELDS}
    out['stream_sizes'] = list(gauss.stream_sizes)
    out['stream_names'] = list(gauss.stream_names)
    if 'pred_occupancy' in sample:
        out['occupancy'] = _tensor_np(sample.pred_occupancy)
    return out


def scene_frames(infos: Sequence[Mapping], data_root: str) -> list[dict]:
    """Frames of info entries in scene order (scenes in order of first appearance, then ``frame_idx``
    or timestamp), the first of each scene flagged ``new_sequence``."""
    first: dict[str, int] = {}
    for info in infos:
        first.setdefault(str(info.get('scene_token', 'scene')), len(first))

    def key(info: Mapping) -> tuple:
        return (
            first[str(info.get('scene_token', 'scene'))],
            info.get('frame_idx', 0),
            float(info['timestamp']),
        )

    frames, prev = [], None
    for info in sorted(infos, key=key):
        scene = str(info.get('scene_token', 'scene'))
        frames.append(frame_from_info(info, data_root, new_sequence=scene != prev))
        prev = scene
    return frames


def info_file_frames(ann_file: str, data_root: str | None = None, limit: int | None = None) -> list[dict]:
    """The frames of an info file in scene order (see :func:`scene_frames`), the first ``limit``.

    Args:
        ann_file: the info file (.pkl); its errors name the file.
        data_root: folder the info file's image paths resolve against; default: the info file's folder.
        limit: at most this many frames (None: all).
    """
    if limit is not None and limit < 1:
        # frames[:-1] would drop the last frame without a word, frames[:0] run nothing
        raise ValueError(f'limit must be a positive number of frames or None (all), got {limit}')
    root = data_root or osp.dirname(osp.abspath(ann_file))
    return scene_frames(load_data_list(ann_file), root)[:limit]


def load_data_list(ann_file: str) -> list[dict]:
    """The ``data_list`` of an mmdet3d v2 info file, non-empty.

    Raises:
        FileNotFoundError / DataFileError: the file is missing or cannot be parsed (named).
        ValueError: it holds no ``data_list`` list, or an empty one (the file and its keys named).
    """
    from ..datasets.file_io import load_info_file

    data = load_info_file(ann_file)
    if not isinstance(data, Mapping) or not isinstance(data.get('data_list'), list):
        keys = sorted(map(str, data)) if isinstance(data, Mapping) else type(data).__name__
        raise ValueError(
            f'info file {ann_file} holds no data_list (it has {keys}): expected an mmdet3d v2 info file '
            'dict(metainfo=..., data_list=[...]) as tools/create_data.py writes'
        )
    if not data['data_list']:
        raise ValueError(f'info file {ann_file} has an empty data_list: no frame to run')
    return data['data_list']
