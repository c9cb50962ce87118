"""Offline 4D-POT evaluation of prediction files (ours or another system's), e.g.

    python tools/eval_predictions.py work_dirs/preds --layout ours \\
        --ann-file data/nuscenes/lags_infos_val.pkl
    python tools/eval_predictions.py release_preds --layout official \\
        --ann-file data/waymo/infos_val.pkl --dataset waymo --region both --out results.json

Every frame of the info file must have ``<PRED_DIR>/<scene>/<token>.npz`` with ``pano_sem`` and
``pano_inst`` (integers over the GT grid); ``<scene>`` is the info's ``scene_token`` (or the key
given by ``--scene-key``). ``--layout`` (required, never guessed) states the stored axis order:
``ours`` [X, Y, Z] (the GT grid's, what ``Occ4DPanopticMetric(save_dir=...)`` writes) or
``official`` [Z, Y, X] (the authors' release: -1 = no instance and track ids from 0, read as our
ids + 1 so that track 0 stays an instance). A missing or malformed file stops the evaluation
with its name: a silently skipped frame would inflate the scores, and a frame the info file lists
twice would count twice, so that stops it too. GT comes from each info's ``occ_path``
(``labels.npz`` with ``semantics``, ``instances`` and the mask keys), relative to ``--data-root``.
File formats and both regions: docs/evaluation.md.
"""

from __future__ import annotations

import argparse
import json
import math
import numbers
import zipfile
import zlib
from collections.abc import Sequence
from pathlib import Path

import mmengine
import numpy as np

from lags.datasets.occ3d_classes import (
    OCC3D_NUSCENES_CLASSES,
    OCC3D_NUSCENES_PALETTE,
    OCC3D_NUSCENES_THING_CLASSES,
    OCC3D_WAYMO_CLASSES,
    OCC3D_WAYMO_PALETTE,
    OCC3D_WAYMO_THING_CLASSES,
    class_metainfo,
)
from lags.evaluation.functional import (
    LAYOUTS,
    REGIONS,
    PredictionFileError,
    STQAccumulator,
    format_iou_table,
    load_prediction,
    prediction_path,
    to_percent,
)


def _preset(classes: tuple, thing_classes: tuple, palette: tuple, mask_keys: tuple) -> dict:
    meta = class_metainfo(classes, thing_classes, palette)
    return dict(
        num_classes=len(classes),
        free_label=meta['free_label'],
        thing_classes=tuple(meta['thing_class_ids']),
        class_names=classes,
        mask_keys=mask_keys,
    )


#: Label conventions per benchmark (docs/metrics.md); the mask is the AND of the listed GT arrays.
DATASETS = {
    'nuscenes': _preset(
        OCC3D_NUSCENES_CLASSES, OCC3D_NUSCENES_THING_CLASSES, OCC3D_NUSCENES_PALETTE, ('mask_camera',)
    ),
    'waymo': _preset(
        OCC3D_WAYMO_CLASSES, OCC3D_WAYMO_THING_CLASSES, OCC3D_WAYMO_PALETTE, ('mask_camera', 'infov')
    ),
}
GT_SEM_KEY = 'semantics'
GT_INST_KEY = 'instances'
GT_FILE_NAME = 'labels.npz'
#: How many missing prediction files (or duplicated frames) an error lists by name.
MAX_LISTED_MISSING = 10
#: Number of axes of a GT grid ([X, Y, Z]).
GRID_NDIM = 3


class InputFileError(ValueError):
    """An info or GT file that cannot be read or would be scored wrongly (the message names it)."""


def load_infos(ann_file: str | Path) -> list[dict]:
    """The ``data_list`` of an mmdet3d v2 info file (or a bare list of infos).

    Raises:
        FileNotFoundError: the file is missing (named).
        InputFileError: the file cannot be parsed (not a pickle / JSON mmengine can read) or holds
            no non-empty list of infos; the message names the file.
        KeyError: an info dict without ``data_list``.
    """
    if not Path(ann_file).is_file():
        raise FileNotFoundError(f'info file {ann_file} is missing')
    try:
        infos = mmengine.load(str(ann_file))
    except Exception as error:  # unpickling garbage raises almost any type; all mean "unreadable"
        raise InputFileError(
            f'info file {ann_file} cannot be read ({type(error).__name__}: {error}); expected an '
            'mmdet3d v2 info file (.pkl or .json)'
        ) from error
    if isinstance(infos, dict):
        if 'data_list' not in infos:
            raise KeyError(f'{ann_file}: an info dict must have "data_list" (it has {sorted(infos)})')
        infos = infos['data_list']
    if not isinstance(infos, list) or not infos:
        raise InputFileError(f'{ann_file}: expected a non-empty list of frame infos')
    return infos


def check_unique_frames(frames: Sequence[tuple[object, int, object]], ann_file: str | Path) -> None:
    """Every frame (scene, frame_idx, token) once: by (scene, frame_idx) and by (scene, token).

    Raises:
        InputFileError: naming the info file, how many frames repeat, and the first few (frame,
            token, scene, how often and at which info indices).
    """
    by_index: dict[tuple, list[int]] = {}
    by_token: dict[tuple, list[int]] = {}
    for index, (scene, frame_idx, token) in enumerate(frames):
        by_index.setdefault((scene, frame_idx), []).append(index)
        by_token.setdefault((scene, token), []).append(index)
    repeated = sorted(
        {tuple(indices) for indices in (*by_index.values(), *by_token.values()) if len(indices) > 1}
    )
    if repeated:
        named = '; '.join(
            f'frame {frames[indices[0]][1]} (token {frames[indices[0]][2]!r}) of scene '
            f'{frames[indices[0]][0]!r} {len(indices)} times (infos {list(indices)})'
            for indices in repeated[:MAX_LISTED_MISSING]
        )
        raise InputFileError(
            f'info file {ann_file} lists {len(repeated)} frame(s) more than once, which would count '
            f'them more than once: {named}' + (' ...' if len(repeated) > MAX_LISTED_MISSING else '')
        )


def gt_file(info: dict, data_root: Path) -> Path:
    """``occ_path`` (a labels.npz or its folder), relative to ``data_root`` unless absolute."""
    path = Path(info['occ_path'])
    if path.suffix != '.npz':
        path = path / GT_FILE_NAME
    return path if path.is_absolute() else data_root / path


def load_gt(path: Path, mask_keys: Sequence[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(semantics, instances, mask) of one GT file, each (X, Y, Z); mask = AND of ``mask_keys``.

    Raises:
        FileNotFoundError: the file is missing.
        KeyError: a key is missing (file and keys named).
        InputFileError: the file is not a readable .npz, or an array is not an integer / bool
            (X, Y, Z) grid of the semantics' shape (file, key, dtype or shape named).
    """
    if not path.is_file():
        raise FileNotFoundError(f'GT file {path} is missing')
    try:
        data = np.load(path, allow_pickle=False)
        if not isinstance(data, np.lib.npyio.NpzFile):
            raise InputFileError(f'GT file {path} holds a single .npy array, not an .npz archive')
        with data:
            missing = [k for k in (GT_SEM_KEY, GT_INST_KEY, *mask_keys) if k not in data.files]
            if missing:
                raise KeyError(f'GT file {path} lacks {missing} (it has {sorted(data.files)})')
            arrays = {key: data[key] for key in (GT_SEM_KEY, GT_INST_KEY, *mask_keys)}
    except (InputFileError, KeyError):
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as error:
        raise InputFileError(f'GT file {path} is not a readable .npz file: {error}') from error
    shape = arrays[GT_SEM_KEY].shape
    for key, array in arrays.items():
        if array.dtype.kind not in 'iub':
            raise InputFileError(f'GT file {path}: {key} has dtype {array.dtype}, not integer or bool')
        if array.ndim != GRID_NDIM or array.shape != shape:
            raise InputFileError(
                f'GT file {path}: {key} has shape {array.shape}, expected an [X, Y, Z] grid'
                + ('' if key == GT_SEM_KEY else f' of the {GT_SEM_KEY} shape {shape}')
            )
    mask = np.ones(shape, bool)
    for key in mask_keys:
        mask &= arrays[key] != 0
    return arrays[GT_SEM_KEY], arrays[GT_INST_KEY], mask


def checked_infos(
    ann_file: str | Path, scene_key: str = 'scene_token', required: tuple[str, ...] = ()
) -> list[dict]:
    """The infos of ``ann_file`` (:func:`load_infos`), each a dict with a token, scene, integer
    ``frame_idx`` and the ``required`` keys, no frame listed twice (:func:`check_unique_frames`).

    Raises:
        KeyError / InputFileError: an info lacks a key, is no dict or has a non-integer ``frame_idx``
            (the info file and the info named).
    """
    infos = load_infos(ann_file)
    for index, info in enumerate(infos):
        if not isinstance(info, dict):
            raise InputFileError(f'{ann_file}: info {index} is a {type(info).__name__}, not a dict')
        missing = [k for k in ('token', scene_key, 'frame_idx', *required) if k not in info]
        if missing:
            raise KeyError(f'{ann_file}: info {index} ({info.get("token", "no token")}) lacks {missing}')
        if not isinstance(info['frame_idx'], numbers.Integral) or isinstance(info['frame_idx'], bool):
            raise InputFileError(
                f'{ann_file}: info {index} ({info["token"]}) has frame_idx {info["frame_idx"]!r}, '
                'not an integer'
            )
    check_unique_frames([(i[scene_key], int(i['frame_idx']), i['token']) for i in infos], ann_file)
    return infos


def checked_frames(
    pred_dir: str | Path, ann_file: str | Path, scene_key: str = 'scene_token'
) -> list[tuple[dict, Path]]:
    """(info, prediction file) of every frame of ``ann_file``, in the info file's order.

    Each info passes :func:`checked_infos` with an ``occ_path``, and every prediction file exists
    (also used by ``tools/analysis/track_report.py``).

    Raises:
        KeyError / InputFileError: as :func:`evaluate` (the info and file named).
        PredictionFileError: prediction files are missing (counted, the first few named).
    """
    infos = checked_infos(ann_file, scene_key, required=('occ_path',))
    frames = [(info, prediction_path(pred_dir, info[scene_key], info['token'])) for info in infos]
    absent = [path for _, path in frames if not path.is_file()]
    if absent:
        listed = ', '.join(str(p) for p in absent[:MAX_LISTED_MISSING])
        raise PredictionFileError(
            f'{len(absent)} of {len(frames)} prediction files are missing: {listed}'
            + (' ...' if len(absent) > MAX_LISTED_MISSING else '')
        )
    return frames


def evaluate(
    pred_dir: str | Path,
    ann_file: str | Path,
    data_root: str | Path | None = None,
    *,
    layout: str,
    regions: Sequence[str] = ('visible',),
    dataset: str = 'nuscenes',
    scene_key: str = 'scene_token',
    ignore_label: int = 255,
) -> dict[str, dict]:
    """Region -> :meth:`STQAccumulator.compute` result over every frame of ``ann_file``.

    ``layout`` (keyword, required): the stored axis order of the prediction files, ``'ours'``
    ([X, Y, Z]) or ``'official'`` ([Z, Y, X]); see ``lags.evaluation.functional.prediction_io``.

    Raises:
        PredictionFileError: a prediction file is missing (all missing ones are counted, the first
            few named) or malformed (named; a shape that does not fit ``layout`` names the layout,
            the expected and the found shape).
        InputFileError: the info file cannot be read or lists a frame twice (frame and file
            named), or a GT file is corrupt or of the wrong dtype / shape (named).
        KeyError / FileNotFoundError: an info lacks a key, or a GT file is missing or incomplete.
    """
    if dataset not in DATASETS:
        raise ValueError(f'dataset must be one of {sorted(DATASETS)}, got {dataset!r}')
    if layout not in LAYOUTS:
        raise ValueError(f'layout must be one of {LAYOUTS}, got {layout!r}')
    preset = DATASETS[dataset]
    data_root = Path(ann_file).parent if data_root is None else Path(data_root)
    frames = checked_frames(pred_dir, ann_file, scene_key)

    accumulators = {
        region: STQAccumulator(
            num_classes=preset['num_classes'],
            free_label=preset['free_label'],
            thing_classes=preset['thing_classes'],
            ignore_label=ignore_label,
            region=region,
        )
        for region in regions
    }
    for info, path in frames:
        gt_path = gt_file(info, data_root)
        gt_sem, gt_inst, mask = load_gt(gt_path, preset['mask_keys'])
        pred_sem, pred_inst = load_prediction(path, gt_sem.shape, layout=layout)
        for accumulator in accumulators.values():
            try:
                accumulator.update(
                    info[scene_key],
                    int(info['frame_idx']),
                    gt_sem,
                    gt_inst,
                    pred_sem,
                    pred_inst,
                    mask,
                    frame_key=info['token'],
                )
            except (TypeError, ValueError) as error:
                raise PredictionFileError(f'prediction file {path} (GT {gt_path}): {error}') from error
    return {region: accumulator.compute() for region, accumulator in accumulators.items()}


def main(argv: Sequence[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument('pred_dir', help='folder with <scene>/<token>.npz prediction files')
    parser.add_argument(
        '--layout',
        required=True,
        choices=LAYOUTS,
        help="axis order of the stored arrays: 'ours' [X, Y, Z] (what our metric writes) or "
        "'official' [Z, Y, X], -1 = no instance, track ids from 0 (the authors' release); required, "
        'never guessed from the shapes',
    )
    parser.add_argument('--ann-file', required=True, help='mmdet3d v2 info file (.pkl / .json) of the split')
    parser.add_argument(
        '--data-root', default=None, help="root of the infos' occ_path (default: the info file's folder)"
    )
    parser.add_argument(
        '--region',
        choices=(*REGIONS, 'both'),
        default='visible',
        help="'visible': the corrected metric (default); 'occupied': TrackOcc's legacy region",
    )
    parser.add_argument('--dataset', choices=sorted(DATASETS), default='nuscenes')
    parser.add_argument('--scene-key', default='scene_token', help='info key naming the <scene> folder')
    parser.add_argument('--ignore-label', type=int, default=255)
    parser.add_argument('--out', default=None, help='write the percent metrics to this .json file')
    args = parser.parse_args(argv)

    regions = REGIONS if args.region == 'both' else (args.region,)
    results = evaluate(
        args.pred_dir,
        args.ann_file,
        data_root=args.data_root,
        layout=args.layout,
        regions=regions,
        dataset=args.dataset,
        scene_key=args.scene_key,
        ignore_label=args.ignore_label,
    )
    preset = DATASETS[args.dataset]
    print(format_iou_table(preset['class_names'], results, preset['free_label']))
    metrics: dict[str, float] = {}
    for region, result in results.items():
        metrics.update(to_percent(result, region))
    if args.out:
        # JSON has no NaN: undefined values are written as null.
        with open(args.out, 'w') as file:
            json.dump({k: None if math.isnan(v) else v for k, v in metrics.items()}, file, indent=2)
    return metrics


if __name__ == '__main__':
    try:
        main()
    except (PredictionFileError, InputFileError, FileNotFoundError) as error:
        raise SystemExit(f'error: {error}') from None
    except KeyError as error:  # str(KeyError) would quote the message
        raise SystemExit(f'error: {error.args[0]}') from None
