"""mmengine metric for 4D panoptic occupancy tracking: STQ, AQ, STQ_1, AQ_1, mIoU, IoU in percent.

Each data sample given to :meth:`Occ4DPanopticMetric.process` is a dict (mmengine's evaluator
passes ``data_sample.to_dict()``) or a ``BaseDataElement`` such as ``Det3DDataSample``, with:

================  =====================  ======================================================
key               type / shape           meaning
================  =====================  ======================================================
scene_token       hashable (str)         sequence id; track ids are matched within it
frame_idx         int                    position of the frame in its sequence
token             str (or sample_idx)    frame token: identifies the frame, names saved files
pred_pano_sem     (X, Y, Z) int          predicted class per voxel, in [0, num_classes)
pred_pano_inst    (X, Y, Z) int          predicted track id per voxel, 0 = none
gt_pano_sem       (X, Y, Z) int          GT class per voxel, ``ignore_label`` not scored
gt_pano_inst      (X, Y, Z) int          GT instance id per voxel, 0 = none
mask_camera       (X, Y, Z) bool / 0-1   visible region (Waymo: mask_camera & infov)
================  =====================  ======================================================

Tensors may live on any device; a missing key raises a KeyError naming it. A frame is identified
by (scene_token, frame_idx) and by (scene_token, token): the same frame scored twice -- in one
rank or across ranks -- is a ValueError naming it, never a silently skewed score.
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence
from typing import Any

from mmdet3d.registry import METRICS
from mmengine.evaluator import BaseMetric
from mmengine.logging import print_log
from mmengine.structures import BaseDataElement

from ...datasets.occ3d_classes import OCC3D_NUSCENES_CLASSES
from ..functional import (
    REGIONS,
    STQAccumulator,
    format_iou_table,
    prediction_path,
    save_prediction,
    to_percent,
)
from ..functional.prediction_io import LAYOUT_AXES

#: Keys every data sample must carry (see the module docstring).
REQUIRED_KEYS = (
    'scene_token',
    'frame_idx',
    'pred_pano_sem',
    'pred_pano_inst',
    'gt_pano_sem',
    'gt_pano_inst',
    'mask_camera',
)
#: Frame-token keys, in order of preference; every data sample must carry one of them.
TOKEN_KEYS = ('token', 'sample_idx')
#: Key under which :meth:`Occ4DPanopticMetric.evaluate` sends rank 0's error to every rank.
ERROR_KEY = '_error'


def _scalar(value: Any) -> Any:
    """A 0-d tensor / numpy scalar as a Python value (so equal frames compare and hash equal)."""
    return value.item() if hasattr(value, 'item') and not isinstance(value, str) else value


@METRICS.register_module()
class Occ4DPanopticMetric(BaseMetric):
    """4D-POT metrics of the paper (``docs/metrics.md``), wrapping :class:`STQAccumulator`.

    Distributed evaluation: every sample leaves one record of sparse counts in ``self.results``
    (a few kB: the frame's confusion entries and tube sizes, never voxel arrays) with its frame
    identity. mmengine's ``collect_results`` gathers the records of all ranks and drops the
    sampler's padding duplicates (which a per-rank running sum could not undo); rank 0 checks
    that no frame (scene_token, frame_idx) or (scene_token, token) occurs twice and merges them
    with :meth:`STQAccumulator.merge` (which checks again), additive even when a sequence is
    split across ranks.

    Result keys (percent, NaN where undefined): ``STQ, AQ, STQ_1, AQ_1, mIoU, mIoU_things,
    mIoU_stuff, IoU`` for region 'visible' (the corrected metric) and the same with the suffix
    ``_occupied`` for TrackOcc's legacy region. The per-class IoU table goes to the log.

    Args:
        num_classes: classes including ``free``.
        free_label: the class of empty space.
        thing_classes: classes with instances.
        ignore_label: GT class never scored.
        regions: 'visible', 'occupied', or both (a sequence).
        class_names: one name per class, for the table; None (default) takes the dataset's
            ``metainfo['classes']`` when the runner provides it, else the Occ3D-nuScenes names
            (or ``class_<i>`` when their number differs from ``num_classes``).
        save_dir: if given, every prediction is also written to
            ``<save_dir>/<scene_token>/<token>.npz`` (``pano_sem``, ``pano_inst``), the format of
            ``tools/eval_predictions.py``; each rank writes its own samples.
        save_layout: ``'ours'`` ([X, Y, Z]) or ``'official'`` (the authors' release, so their
            evaluation scores our predictions: int64 [Z, Y, X], -1 = no instance, ids from 0, i.e.
            our track id k stored as k - 1, plus ``sample_id`` = token and ``sequence_id`` =
            scene_token); see :func:`lags.evaluation.functional.prediction_io.save_prediction`.
        collect_device, prefix, collect_dir: as in mmengine's ``BaseMetric``.
    """

    default_prefix = 'occ4d'

    def __init__(
        self,
        num_classes: int = 18,
        free_label: int = 17,
        thing_classes: Sequence[int] = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10),
        ignore_label: int = 255,
        regions: str | Sequence[str] = ('visible',),
        class_names: Sequence[str] | None = None,
        save_dir: str | None = None,
        save_layout: str = 'ours',
        collect_device: str = 'cpu',
        prefix: str | None = None,
        collect_dir: str | None = None,
    ) -> None:
        super().__init__(collect_device=collect_device, prefix=prefix, collect_dir=collect_dir)
        regions = (regions,) if isinstance(regions, str) else tuple(regions)
        bad = [r for r in regions if r not in REGIONS]
        if not regions or bad:
            raise ValueError(f'regions must be a non-empty subset of {REGIONS}, got {regions!r}')
        if class_names is not None and len(class_names) != num_classes:
            raise ValueError(
                f'class_names has {len(class_names)} names but num_classes={num_classes}; pass '
                'class_names for this dataset'
            )
        self.regions = tuple(dict.fromkeys(regions))
        self._class_names = None if class_names is None else tuple(class_names)
        self.num_classes = num_classes
        if save_layout not in LAYOUT_AXES:
            raise ValueError(f'save_layout must be one of {sorted(LAYOUT_AXES)}, got {save_layout!r}')
        self.save_dir = save_dir
        self.save_layout = save_layout
        self.accumulator_cfg = dict(
            num_classes=num_classes,
            free_label=free_label,
            thing_classes=tuple(thing_classes),
            ignore_label=ignore_label,
        )
        for region in self.regions:  # validates the settings now rather than at the first sample
            STQAccumulator(**self.accumulator_cfg, region=region)
        self._deferred_error: Exception | None = None
        self._deferring_errors = False

    @staticmethod
    def _as_dict(data_sample: Any) -> dict:
        if isinstance(data_sample, BaseDataElement):
            return data_sample.to_dict()
        if isinstance(data_sample, dict):
            return data_sample
        raise TypeError(
            f'a data sample must be a dict or a BaseDataElement, got {type(data_sample).__name__}'
        )

    def process(self, data_batch: Any, data_samples: Sequence[Any]) -> None:
        """Scores every sample of the batch into one small record of counts per sample.

        Args:
            data_batch: unused (everything is in ``data_samples``).
            data_samples: see the module docstring for the keys.
        """
        for data_sample in data_samples:
            sample = self._as_dict(data_sample)
            missing = [key for key in REQUIRED_KEYS if key not in sample]
            if not any(key in sample for key in TOKEN_KEYS):
                missing.append(' or '.join(TOKEN_KEYS))
            if missing:
                raise KeyError(f'Occ4DPanopticMetric: data sample lacks {missing} (it has {sorted(sample)})')
            token = _scalar(next(sample[k] for k in TOKEN_KEYS if k in sample))
            frame_idx = _scalar(sample['frame_idx'])
            if not isinstance(frame_idx, numbers.Integral):
                raise TypeError(f'data sample {token!r}: frame_idx must be an integer, got {frame_idx!r}')
            scene = _scalar(sample['scene_token'])
            states = {}
            for region in self.regions:
                accumulator = STQAccumulator(**self.accumulator_cfg, region=region)
                accumulator.update(
                    scene,
                    int(frame_idx),
                    sample['gt_pano_sem'],
                    sample['gt_pano_inst'],
                    sample['pred_pano_sem'],
                    sample['pred_pano_inst'],
                    sample['mask_camera'],
                    frame_key=token,
                )
                states[region] = accumulator.state_dict()
            if self.save_dir is not None:
                save_prediction(
                    prediction_path(self.save_dir, scene, token),
                    sample['pred_pano_sem'],
                    sample['pred_pano_inst'],
                    layout=self.save_layout,
                    sample_id=str(token),
                    sequence_id=str(scene),
                )
            self.results.append(dict(scene_token=scene, frame_idx=int(frame_idx), token=token, states=states))

    def merged_accumulators(self, results: Sequence[dict]) -> dict[str, STQAccumulator]:
        """Region -> one accumulator over all records (the records of every rank).

        Raises:
            ValueError: a frame that occurs twice, by (scene_token, frame_idx) or by
                (scene_token, token): it would count twice.
        """
        by_index: dict[tuple, Any] = {}
        by_token: dict[tuple, Any] = {}
        for record in results:
            scene, frame_idx, token = record['scene_token'], record['frame_idx'], record['token']
            first = by_index.get((scene, frame_idx))
            if first is None and (scene, token) in by_token:
                first = (by_token[scene, token], token)
            if first is not None:
                raise ValueError(
                    f'frame {frame_idx} (token {token!r}) of scene {scene!r} was scored twice (first '
                    f'as frame {first[0]}, token {first[1]!r}); a frame counted twice skews the '
                    'scores (a sampler that repeats frames, or padding that collect_results kept?)'
                )
            by_index[scene, frame_idx] = (frame_idx, token)
            by_token[scene, token] = frame_idx
        merged = {}
        for region in self.regions:
            accumulator = STQAccumulator(**self.accumulator_cfg, region=region)
            for record in results:
                accumulator.merge(STQAccumulator.from_state_dict(record['states'][region]))
            merged[region] = accumulator
        return merged

    @property
    def class_names(self) -> tuple[str, ...]:
        """Names for the IoU table: given, else the dataset's classes, else a fallback."""
        if self._class_names is not None:
            return self._class_names
        classes = (self.dataset_meta or {}).get('classes')
        if classes is not None and len(classes) == self.num_classes:
            return tuple(classes)
        if len(OCC3D_NUSCENES_CLASSES) == self.num_classes:
            return OCC3D_NUSCENES_CLASSES
        return tuple(f'class_{i}' for i in range(self.num_classes))

    def evaluate(self, size: int) -> dict:
        """mmengine's ``BaseMetric.evaluate``, except that an error of :meth:`compute_metrics` (a
        frame scored twice, say) is raised on every rank.

        mmengine runs ``compute_metrics`` on rank 0 alone and then broadcasts its result; an error
        raised there would leave the other ranks waiting in that broadcast until the collective
        times out. Here rank 0 broadcasts the error instead, re-raises the original, and every
        other rank raises it too (a ``ValueError`` for a ``ValueError``, else a ``RuntimeError``).
        """
        self._deferred_error, self._deferring_errors = None, True
        try:
            metrics = super().evaluate(size)
        finally:
            self._deferring_errors = False
        if self._deferred_error is not None:  # rank 0
            error, self._deferred_error = self._deferred_error, None
            raise error
        failed = next((v for k, v in metrics.items() if k.rsplit('/', 1)[-1] == ERROR_KEY), None)
        if failed is not None:
            kind, message = failed
            raise (ValueError if kind == 'ValueError' else RuntimeError)(f'on rank 0: {message}')
        return metrics

    def compute_metrics(self, results: list) -> dict[str, float]:
        """Percent metrics of every requested region; logs the per-class IoU table.

        Raises:
            ValueError: a frame occurs twice in ``results`` (see :meth:`merged_accumulators`).
        """
        if not self._deferring_errors:
            return self._compute_metrics(results)
        try:
            return self._compute_metrics(results)
        except Exception as error:  # any error must reach the other ranks (see evaluate)
            self._deferred_error = error
            return {ERROR_KEY: (type(error).__name__, str(error))}

    def _compute_metrics(self, results: list) -> dict[str, float]:
        computed = {region: acc.compute() for region, acc in self.merged_accumulators(results).items()}
        table = format_iou_table(self.class_names, computed, self.accumulator_cfg['free_label'])
        print_log(f'4D-POT metrics over {len(results)} frames:\n{table}', logger='current')
        metrics: dict[str, float] = {}
        for region, result in computed.items():
            metrics.update(to_percent(result, region))
        return metrics
