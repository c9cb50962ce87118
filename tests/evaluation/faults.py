"""Bad evaluation inputs for the fault sweep (tests/reliability/test_fault_sweep.py): makers
(tmp_path -> bad input) and runners (bad input -> the operation under test), one pair per case.

Each maker builds the smallest input that shows its fault: a 3 x 3 x 2 grid, one scene, one or two
frames. The hand cases of the evaluation tests (tests/evaluation/test_*.py) check the same faults in
more detail; these keep them in the one-line-per-case sweep.
"""

from __future__ import annotations

import importlib.util
import os.path as osp
from pathlib import Path
from typing import Any

import mmengine
import numpy as np

from ..conftest import REPO_ROOT

#: (X, Y, Z) of the grids built here; X == Y, so a [Y, X, Z] array has the grid's shape.
GRID = (3, 3, 2)
CAR = 4  # an Occ3D-nuScenes thing class
FRAME_TOKEN = 't0'
SCENE = 's'


def _eval_tool() -> Any:
    path = osp.join(REPO_ROOT, 'tools', 'eval_predictions.py')
    spec = importlib.util.spec_from_file_location('eval_predictions', path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _frame() -> tuple:
    """gt_sem, gt_inst, pred_sem, pred_inst, mask of one frame: a car split over two tracks."""
    gt_sem = np.full(GRID, CAR, np.uint8)
    pred_inst = np.ones(GRID, np.int64)
    pred_inst[0] = 2
    return gt_sem, np.ones(GRID, np.int64), gt_sem.copy(), pred_inst, np.ones(GRID, bool)


# ---------------------------------------------------------------- the accumulator and the metric
def accumulator_holding_a_frame(_tmp_path: Path) -> tuple:
    """(an STQAccumulator holding frame 0 of scene 's', that frame's update arguments)."""
    from lags.evaluation.functional import STQAccumulator

    accumulator = STQAccumulator()
    accumulator.update(SCENE, 0, *_frame(), frame_key=FRAME_TOKEN)
    return accumulator, (SCENE, 0, *_frame())


def update_again(bad: tuple) -> None:
    accumulator, args = bad
    accumulator.update(*args, frame_key=FRAME_TOKEN)


def two_accumulators_holding_a_frame(tmp_path: Path) -> tuple:
    return accumulator_holding_a_frame(tmp_path)[0], accumulator_holding_a_frame(tmp_path)[0]


def merge(bad: tuple) -> Any:
    return bad[0].merge(bad[1])


def metric_that_scored_a_frame_twice(_tmp_path: Path) -> Any:
    """An Occ4DPanopticMetric whose records hold frame 0 of scene 's' twice."""
    from lags.evaluation.metrics import Occ4DPanopticMetric

    gt_sem, gt_inst, pred_sem, pred_inst, mask = _frame()
    sample = dict(
        scene_token=SCENE,
        frame_idx=0,
        token=FRAME_TOKEN,
        gt_pano_sem=gt_sem,
        gt_pano_inst=gt_inst,
        pred_pano_sem=pred_sem,
        pred_pano_inst=pred_inst,
        mask_camera=mask,
    )
    metric = Occ4DPanopticMetric()
    metric.process({}, [sample, dict(sample)])
    return metric


def evaluate_metric(metric: Any) -> dict:
    return metric.evaluate(len(metric.results))


# ---------------------------------------------------------------- offline evaluation
def _split(tmp_path: Path, repeats: int = 1) -> tuple[Path, Path]:
    """(pred_dir, info file) of one scene with one frame, the info listing it ``repeats`` times."""
    from lags.evaluation.functional import prediction_path, save_prediction

    gt_sem, gt_inst, pred_sem, pred_inst, mask = _frame()
    np.savez(tmp_path / 'labels.npz', semantics=gt_sem, instances=gt_inst, mask_camera=mask.astype(np.uint8))
    save_prediction(prediction_path(tmp_path / 'preds', SCENE, FRAME_TOKEN), pred_sem, pred_inst)
    info = dict(token=FRAME_TOKEN, scene_token=SCENE, frame_idx=0, occ_path='labels.npz')
    mmengine.dump(
        dict(metainfo={}, data_list=[dict(info) for _ in range(repeats)]), str(tmp_path / 'infos_val.pkl')
    )
    return tmp_path / 'preds', tmp_path / 'infos_val.pkl'


def split_listing_a_frame_4_times(tmp_path: Path) -> tuple[Path, Path]:
    return _split(tmp_path, repeats=4)


def split_with_corrupt_labels(tmp_path: Path) -> tuple[Path, Path]:
    split = _split(tmp_path)
    (tmp_path / 'labels.npz').write_bytes(b'PK\x03\x04 this is not a zip archive')
    return split


def split_with_info_file(make_info: Any) -> Any:
    """A split whose info file is replaced by ``make_info(tmp_path)`` (a path)."""

    def make(tmp_path: Path) -> tuple[Path, Path]:
        pred_dir, _ = _split(tmp_path)
        return pred_dir, Path(make_info(tmp_path))

    return make


def eval_predictions(split: tuple[Path, Path]) -> dict:
    pred_dir, ann_file = split
    return _eval_tool().evaluate(pred_dir, ann_file, layout='ours')


# ---------------------------------------------------------------- prediction layouts
def transposed_prediction_with_marker(tmp_path: Path) -> str:
    """A [Y, X, Z] prediction (X == Y: its shape is the grid's) whose writer recorded 'YXZ'."""
    _, _, pred_sem, pred_inst, _ = _frame()
    path = tmp_path / 'pred.npz'
    np.savez(
        path,
        pano_sem=pred_sem.transpose(1, 0, 2),
        pano_inst=pred_inst.transpose(1, 0, 2),
        layout=np.array('YXZ'),
    )
    return str(path)


def release_prediction(tmp_path: Path) -> str:
    """A prediction in the release's [Z, Y, X] layout, without a marker (as the release writes)."""
    _, _, pred_sem, pred_inst, _ = _frame()
    path = tmp_path / 'pred.npz'
    np.savez(path, pano_sem=pred_sem.transpose(2, 1, 0), pano_inst=pred_inst.transpose(2, 1, 0))
    return str(path)


def cube_prediction_of_ours(tmp_path: Path) -> str:
    """One of our files (marker 'XYZ') on a cube, where [X, Y, Z] and [Z, Y, X] shapes agree."""
    from lags.evaluation.functional import save_prediction

    path = tmp_path / 'pred.npz'
    save_prediction(path, np.zeros((2, 2, 2), np.uint8), np.zeros((2, 2, 2), np.int64))
    return str(path)


def load_pred_as(layout: str, grid: tuple[int, ...] = GRID) -> Any:
    def run(path: str) -> tuple:
        from lags.evaluation.functional import load_prediction

        return load_prediction(path, grid, layout=layout)

    return run
