"""Tracking report: where the instance and association errors of prediction folders come from.

    python tools/analysis/track_report.py LaGS=work_dirs/preds_lags Per-Frame=work_dirs/preds_pf \\
        --ann-file data/synthetic/synthetic_infos_val.pkl --layout ours [--out-json report.json]

Each ``NAME=PRED_DIR`` is a folder of ``<scene>/<token>.npz`` prediction files in ``--layout``
(``ours`` or ``official``), read and checked like ``tools/eval_predictions.py`` does (same info,
GT and prediction readers, same errors). Instances are restricted to the region the STQ metric
scores (``--region``, default ``visible``: GT != ignore and the camera mask of the dataset preset).
Three tables, one column per method, rows per thing class (majority class of an instance's
voxels) and ``all``:

- per frame: recall and precision at mask IoU 0.25 and 0.5, one-to-one matching per frame
  (Hungarian on the IoU, pairs below the threshold excluded), class-agnostic, counts summed over
  frames;
- per GT track (a GT id of a scene over the frames it is in the region): the fraction of its frames
  matched at IoU 0.5, id switches (the matched predicted id differs from the one last matched) and
  fragments (a matched track becomes unmatched and is matched again), mean / median / total;
- predicted instances that are "tracked" (their id was in an earlier frame of the scene) vs "fresh":
  how many, the mean IoU with their best GT instance, and precision at 0.5.
Definitions: docs/tracking.md ("Tracking report").
"""

from __future__ import annotations

import argparse
import json
import math
import os.path as osp
import sys
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

sys.path.insert(0, osp.dirname(osp.dirname(osp.abspath(__file__))))
from eval_predictions import DATASETS, InputFileError, checked_frames, gt_file, load_gt

from lags.evaluation.functional import LAYOUTS, REGIONS, PredictionFileError, load_prediction

#: Mask IoU thresholds of the per-frame recall / precision.
IOU_THRESHOLDS = (0.25, 0.5)
#: Mask IoU at which a GT track counts as matched in a frame (and a query as correct).
TRACK_IOU = 0.5
#: Our "no instance" id (``load_prediction`` returns it for both layouts; GT uses it too).
NO_INSTANCE = 0
#: The row of every instance whatever its class.
ALL = 'all'
GROUPS = ('tracked', 'fresh')


def _nan_ratio(num: float, den: float) -> float:
    return float(num) / den if den else math.nan


def scored_region(
    gt_sem: np.ndarray, mask: np.ndarray, region: str, ignore_label: int, free_label: int
) -> np.ndarray:
    """The voxels the STQ metric scores (``STQAccumulator._count_frame``): GT != ignore and the
    mask, and for ``'occupied'`` also GT != free. Same shape as ``gt_sem``, bool."""
    keep = (gt_sem != ignore_label) & (mask != 0)
    if region == 'occupied':
        keep &= gt_sem != free_label
    return keep


def frame_instances(
    gt_sem: np.ndarray,
    gt_inst: np.ndarray,
    pred_sem: np.ndarray,
    pred_inst: np.ndarray,
    keep: np.ndarray,
    num_classes: int,
) -> dict[str, np.ndarray]:
    """The instances of one frame inside the region ``keep`` and their pairwise mask IoU.

    Args:
        gt_sem / gt_inst / pred_sem / pred_inst: (X, Y, Z) integer grids; instance id 0 = none.
        keep: (X, Y, Z) bool, the scored region.
        num_classes: classes of the label space (``gt_sem`` may also hold the ignore label).

    Returns:
        ``gt_ids`` (G,), ``gt_cls`` (G,) majority GT class, ``gt_class_counts`` (G, num_classes)
        voxels per class, ``pred_ids`` (P,), ``pred_cls`` (P,) majority predicted class, ``iou``
        (G, P) float64 voxel IoU.
    """
    gi, pi = gt_inst[keep].astype(np.int64), pred_inst[keep].astype(np.int64)
    gs, ps = gt_sem[keep].astype(np.int64), pred_sem[keep].astype(np.int64)
    gt_ids, g_index = np.unique(gi, return_inverse=True)
    pred_ids, p_index = np.unique(pi, return_inverse=True)
    g_index, p_index = g_index.reshape(-1), p_index.reshape(-1)
    num_g, num_p = len(gt_ids), len(pred_ids)
    gt_counts = np.bincount(g_index * num_classes + gs, minlength=num_g * num_classes)
    gt_counts = gt_counts.reshape(num_g, num_classes)
    pred_counts = np.bincount(p_index * num_classes + ps, minlength=num_p * num_classes)
    pred_counts = pred_counts.reshape(num_p, num_classes)
    inter = np.bincount(g_index * num_p + p_index, minlength=num_g * num_p).reshape(num_g, num_p)
    g_size, p_size = inter.sum(1), inter.sum(0)
    g_real, p_real = gt_ids != NO_INSTANCE, pred_ids != NO_INSTANCE
    inter = inter[g_real][:, p_real].astype(np.float64)
    union = g_size[g_real][:, None] + p_size[p_real][None, :] - inter
    return dict(
        gt_ids=gt_ids[g_real],
        gt_cls=gt_counts[g_real].argmax(1),
        gt_class_counts=gt_counts[g_real],
        pred_ids=pred_ids[p_real],
        pred_cls=pred_counts[p_real].argmax(1),
        iou=np.divide(inter, union, out=np.zeros_like(inter), where=union > 0),
    )


def match(iou: np.ndarray, threshold: float) -> list[tuple[int, int]]:
    """One-to-one (GT index, predicted index) pairs with IoU >= ``threshold``: the assignment of
    largest total IoU among those pairs (Hungarian, ``scipy.optimize.linear_sum_assignment``)."""
    if iou.size == 0:
        return []
    weight = np.where(iou >= threshold, iou, 0.0)
    rows, cols = linear_sum_assignment(weight, maximize=True)
    return [(int(r), int(c)) for r, c in zip(rows, cols) if iou[r, c] >= threshold]


def track_stats(matched: Sequence[int | None]) -> tuple[float, int, int]:
    """(fraction of frames matched, id switches, fragments) of one GT track.

    Args:
        matched: the predicted id matched to the track in each frame it is present, in frame
            order (None = unmatched).

    Id switch: a matched id that differs from the one matched last (gaps skipped). Fragment: a run of
    unmatched frames between two matched frames (py-motmetrics' ``num_fragmentations``).
    """
    hits = [i for i, m in enumerate(matched) if m is not None]
    switches = sum(matched[a] != matched[b] for a, b in zip(hits, hits[1:]))
    fragments = sum(b - a > 1 for a, b in zip(hits, hits[1:]))
    return len(hits) / len(matched), int(switches), int(fragments)


class TrackReport:
    """Accumulates the report of one method frame by frame (a scene's frames in frame order).

    Args:
        class_names: name of every class id.
        thing_classes: the class ids with a row of their own (the others count in ``all`` only).
    """

    def __init__(self, class_names: Sequence[str], thing_classes: Sequence[int]) -> None:
        self.class_names = tuple(class_names)
        self.thing_classes = tuple(int(c) for c in thing_classes)
        self.rows = (*(self.class_names[c] for c in self.thing_classes), ALL)
        # per row and threshold: GT, matched GT, predictions, matched predictions
        self.counts = {row: defaultdict(int) for row in self.rows}
        self.tracks: dict[tuple, list] = {}  # (scene, gt id) -> [matched pred id or None per frame]
        self.track_classes: dict[tuple, np.ndarray] = {}
        self.queries = {row: {g: dict(num=0, matched=0, iou_sum=0.0) for g in GROUPS} for row in self.rows}
        self.seen: dict[object, set] = defaultdict(set)  # scene -> predicted ids of earlier frames
        self.last: dict[object, int] = {}

    def _rows(self, cls: int) -> tuple[str, ...]:
        return (self.class_names[cls], ALL) if cls in self.thing_classes else (ALL,)

    def add(self, scene: object, frame_idx: int, inst: dict[str, np.ndarray], pred_inst: np.ndarray) -> None:
        """One frame: ``inst`` from :func:`frame_instances`; ``pred_inst`` the whole (X, Y, Z)
        predicted id grid (an id anywhere in it, in or out of the region, is "seen")."""
        if scene in self.last and frame_idx <= self.last[scene]:
            raise ValueError(
                f'scene {scene!r}: frame {frame_idx} added after frame {self.last[scene]} (a scene goes in '
                'increasing frame_idx)'
            )
        self.last[scene] = frame_idx
        iou = inst['iou']
        pairs_at = {t: match(iou, t) for t in {*IOU_THRESHOLDS, TRACK_IOU}}
        for threshold in IOU_THRESHOLDS:
            pairs = pairs_at[threshold]
            for cls in inst['gt_cls']:
                for row in self._rows(int(cls)):
                    self.counts[row][f'num_gt@{threshold}'] += 1
            for cls in inst['pred_cls']:
                for row in self._rows(int(cls)):
                    self.counts[row][f'num_pred@{threshold}'] += 1
            for g, p in pairs:
                for row in self._rows(int(inst['gt_cls'][g])):
                    self.counts[row][f'tp_gt@{threshold}'] += 1
                for row in self._rows(int(inst['pred_cls'][p])):
                    self.counts[row][f'tp_pred@{threshold}'] += 1
        gt_match = {g: int(inst['pred_ids'][p]) for g, p in pairs_at[TRACK_IOU]}
        pred_matched = {p for _, p in pairs_at[TRACK_IOU]}
        for g, gid in enumerate(inst['gt_ids'].tolist()):
            key = (scene, gid)
            self.tracks.setdefault(key, []).append(gt_match.get(g))
            counts = inst['gt_class_counts'][g]
            self.track_classes[key] = self.track_classes.get(key, 0) + counts
        best = iou.max(0) if iou.shape[0] else np.zeros(iou.shape[1])
        seen = self.seen[scene]
        for p, pid in enumerate(inst['pred_ids'].tolist()):
            group = 'tracked' if pid in seen else 'fresh'
            for row in self._rows(int(inst['pred_cls'][p])):
                entry = self.queries[row][group]
                entry['num'] += 1
                entry['matched'] += p in pred_matched
                entry['iou_sum'] += float(best[p])
        seen.update(np.unique(pred_inst[pred_inst != NO_INSTANCE]).tolist())

    def compute(self) -> dict[str, dict[str, dict]]:
        """``{'frames': {row: ...}, 'tracks': {row: ...}, 'queries': {row: ...}}``; fractions in
        [0, 1], NaN where undefined (no instance of that row)."""
        frames = {}
        for row in self.rows:
            c = self.counts[row]
            entry = dict(num_gt=c[f'num_gt@{IOU_THRESHOLDS[0]}'], num_pred=c[f'num_pred@{IOU_THRESHOLDS[0]}'])
            for t in IOU_THRESHOLDS:
                entry[f'recall@{t}'] = _nan_ratio(c[f'tp_gt@{t}'], c[f'num_gt@{t}'])
                entry[f'precision@{t}'] = _nan_ratio(c[f'tp_pred@{t}'], c[f'num_pred@{t}'])
            frames[row] = entry
        per_row = defaultdict(list)
        for key, matched in self.tracks.items():
            stats = track_stats(matched)
            for row in self._rows(int(np.argmax(self.track_classes[key]))):
                per_row[row].append(stats)
        tracks = {}
        for row in self.rows:
            stats = np.asarray(per_row[row], np.float64).reshape(-1, 3)
            entry = dict(num_tracks=len(stats))
            for col, name in enumerate(('matched_fraction', 'id_switches', 'fragments')):
                values = stats[:, col]
                entry[f'{name}_mean'] = float(values.mean()) if len(values) else math.nan
                entry[f'{name}_median'] = float(np.median(values)) if len(values) else math.nan
                if name != 'matched_fraction':
                    entry[f'{name}_total'] = int(values.sum())
            tracks[row] = entry
        queries = {}
        for row in self.rows:
            entry = {}
            for group in GROUPS:
                q = self.queries[row][group]
                entry[f'{group}_num'] = q['num']
                entry[f'{group}_mean_best_iou'] = _nan_ratio(q['iou_sum'], q['num'])
                entry[f'{group}_precision@{TRACK_IOU}'] = _nan_ratio(q['matched'], q['num'])
            queries[row] = entry
        return dict(frames=frames, tracks=tracks, queries=queries)


def _check_classes(path: Path, gt_path: Path, gt_sem, pred_sem, num_classes: int, ignore_label: int) -> None:
    if pred_sem.size and (int(pred_sem.min()) < 0 or int(pred_sem.max()) >= num_classes):
        bad = sorted({int(pred_sem.min()), int(pred_sem.max())} - set(range(num_classes)))
        raise PredictionFileError(
            f'prediction file {path}: pred_sem has class {bad}, outside [0, {num_classes})'
        )
    invalid = ((gt_sem < 0) | (gt_sem >= num_classes)) & (gt_sem != ignore_label)
    if invalid.any():
        raise InputFileError(
            f'GT file {gt_path}: semantics has class {np.unique(gt_sem[invalid])[:5].tolist()}, neither '
            f'in [0, {num_classes}) nor ignore_label={ignore_label}'
        )


def report(
    pred_dirs: dict[str, str | Path],
    ann_file: str | Path,
    data_root: str | Path | None = None,
    *,
    layout: str,
    dataset: str = 'nuscenes',
    region: str = 'visible',
    scene_key: str = 'scene_token',
    ignore_label: int = 255,
) -> dict[str, dict]:
    """Method name -> :meth:`TrackReport.compute` over every frame of ``ann_file``.

    Raises:
        ValueError: an unknown dataset / layout / region, or no method.
        PredictionFileError / InputFileError / KeyError / FileNotFoundError: as
            ``tools/eval_predictions.py`` (the file named).
    """
    if dataset not in DATASETS:
        raise ValueError(f'dataset must be one of {sorted(DATASETS)}, got {dataset!r}')
    if layout not in LAYOUTS:
        raise ValueError(f'layout must be one of {LAYOUTS}, got {layout!r}')
    if region not in REGIONS:
        raise ValueError(f'region must be one of {REGIONS}, got {region!r}')
    if not pred_dirs:
        raise ValueError('give at least one NAME=PRED_DIR')
    preset = DATASETS[dataset]
    num_classes = preset['num_classes']
    data_root = Path(ann_file).parent if data_root is None else Path(data_root)
    frames = {name: checked_frames(path, ann_file, scene_key) for name, path in pred_dirs.items()}
    reports = {name: TrackReport(preset['class_names'], preset['thing_classes']) for name in pred_dirs}
    infos = [info for info, _ in next(iter(frames.values()))]  # the same infos for every method
    # scene by scene in frame order: "tracked" and the track bookkeeping need the frames in time
    order = sorted(range(len(infos)), key=lambda i: (str(infos[i][scene_key]), int(infos[i]['frame_idx'])))
    for index in order:
        info = infos[index]
        gt_path = gt_file(info, data_root)
        gt_sem, gt_inst, mask = load_gt(gt_path, preset['mask_keys'])
        keep = scored_region(gt_sem, mask, region, ignore_label, preset['free_label'])
        for name, method_frames in frames.items():
            path = method_frames[index][1]
            pred_sem, pred_inst = load_prediction(path, gt_sem.shape, layout=layout)
            _check_classes(path, gt_path, gt_sem, pred_sem, num_classes, ignore_label)
            if (pred_inst < NO_INSTANCE).any():
                raise PredictionFileError(
                    f'prediction file {path}: pano_inst holds negative ids '
                    f'{np.unique(pred_inst[pred_inst < NO_INSTANCE])[:5].tolist()} (as read in layout '
                    f'{layout!r}, no instance is {NO_INSTANCE} and instances are > 0)'
                )
            inst = frame_instances(gt_sem, gt_inst, pred_sem, pred_inst, keep, num_classes)
            reports[name].add(info[scene_key], int(info['frame_idx']), inst, pred_inst)
    return {name: rep.compute() for name, rep in reports.items()}


#: (section, title, metrics) of the printed tables.
SECTIONS = (
    (
        'frames',
        'Instances per frame (one-to-one Hungarian matching on mask IoU, class-agnostic)',
        ('num_gt', 'num_pred', *(f'{k}@{t}' for t in IOU_THRESHOLDS for k in ('recall', 'precision'))),
    ),
    (
        'tracks',
        f'GT tracks (matched = IoU >= {TRACK_IOU}, one-to-one per frame)',
        (
            'num_tracks',
            'matched_fraction_mean',
            'matched_fraction_median',
            'id_switches_total',
            'id_switches_mean',
            'id_switches_median',
            'fragments_total',
            'fragments_mean',
            'fragments_median',
        ),
    ),
    (
        'queries',
        'Tracked (id seen in an earlier frame of the scene) vs fresh predicted instances',
        tuple(f'{g}_{k}' for g in GROUPS for k in ('num', 'mean_best_iou', f'precision@{TRACK_IOU}')),
    ),
)


#: The counts of a section's row: a class row is printed where one of them is non-zero.
SIZE_KEYS = dict(frames=('num_gt', 'num_pred'), tracks=('num_tracks',), queries=('tracked_num', 'fresh_num'))


def _cell(value) -> str:
    if isinstance(value, float):
        return '-' if math.isnan(value) else f'{value:.3f}'
    return str(value)


def format_report(results: dict[str, dict], region: str = 'visible') -> str:
    """The three tables, one column per method; a class row only where some method has an
    instance of that class."""
    names = list(results)
    width = max(10, *(len(n) for n in names))
    first = next(iter(results.values()))
    label = 2 + max(
        len(f'{row} {key}') for section, _, keys in SECTIONS for row in first[section] for key in keys
    )
    lines = []
    for section, title, keys in SECTIONS:
        lines += [
            '',
            f'== {title}; region {region!r} ==',
            f'{"class / metric":<{label}}' + ''.join(f'{n:>{width + 2}}' for n in names),
        ]
        for row in next(iter(results.values()))[section]:
            if row != ALL and not any(results[n][section][row][k] for n in names for k in SIZE_KEYS[section]):
                continue
            for key in keys:
                lines.append(
                    f'{row + " " + key:<{label}}'
                    + ''.join(f'{_cell(results[n][section][row][key]):>{width + 2}}' for n in names)
                )
    return '\n'.join(lines[1:])


def _json_safe(value):
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, float) and math.isnan(value):
        return None  # JSON has no NaN
    return value


def main(argv: Sequence[str] | None = None) -> dict[str, dict]:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument('methods', nargs='+', metavar='NAME=PRED_DIR')
    parser.add_argument('--ann-file', required=True, help='mmdet3d v2 info file (.pkl / .json) of the split')
    parser.add_argument(
        '--layout',
        required=True,
        choices=LAYOUTS,
        help="axis order of every folder's files: 'ours' [X, Y, Z] or 'official' [Z, Y, X] (the release)",
    )
    parser.add_argument(
        '--data-root', default=None, help="root of the infos' occ_path (default: the info file's folder)"
    )
    parser.add_argument(
        '--dataset', choices=sorted(DATASETS), default='nuscenes', help='label preset (classes, mask keys)'
    )
    parser.add_argument(
        '--region', choices=REGIONS, default='visible', help="the STQ region ('visible' by default)"
    )
    parser.add_argument('--scene-key', default='scene_token', help='info key naming the <scene> folder')
    parser.add_argument('--ignore-label', type=int, default=255)
    parser.add_argument(
        '--out-json', default=None, help='also write the report to this .json file (NaN as null)'
    )
    args = parser.parse_args(argv)
    pred_dirs = {}
    for item in args.methods:
        name, sep, path = item.partition('=')
        if not sep or not name or not path:
            parser.error(f'expected NAME=PRED_DIR, got {item!r}')
        if name in pred_dirs:
            parser.error(f'method name {name!r} given twice')
        pred_dirs[name] = path
    results = report(
        pred_dirs,
        args.ann_file,
        args.data_root,
        layout=args.layout,
        dataset=args.dataset,
        region=args.region,
        scene_key=args.scene_key,
        ignore_label=args.ignore_label,
    )
    print(format_report(results, args.region))
    if args.out_json:
        with open(args.out_json, 'w') as file:
            json.dump(_json_safe(results), file, indent=2)
    return results


if __name__ == '__main__':
    try:
        main()
    except (PredictionFileError, InputFileError, FileNotFoundError, ValueError) as error:
        raise SystemExit(f'error: {error}') from None
    except KeyError as error:
        raise SystemExit(f'error: {error.args[0]}') from None
