"""Random 4D-POT data for the evaluation tests (small grids, several sequences)."""

from __future__ import annotations

import numpy as np

#: A small label space: 6 classes, 5 = free, things 1 and 2 (0, 3, 4 are stuff).
SMALL_CFG = dict(num_classes=6, free_label=5, thing_classes=(1, 2), ignore_label=255)


def random_frames(
    rng: np.random.Generator,
    num_sequences: int = 3,
    num_frames: int = 4,
    shape: tuple[int, ...] = (6, 5, 4),
    num_classes: int = 6,
    ignore_label: int = 255,
    unique_pred_ids: bool = False,
) -> list[tuple]:
    """Frames (seq_id, frame_idx, gt_sem, gt_inst, pred_sem, pred_inst, mask) as numpy arrays.

    GT ids come from a few per-sequence values (so tubes span frames); predicted ids are large and
    partly shared with the GT tubes; ``unique_pred_ids`` gives (almost) every voxel its own
    predicted and GT id, which exercises the sorting path of the pair histogram.
    """
    frames = []
    for s in range(num_sequences):
        seq_id = f'scene-{s}'
        gt_pool = rng.choice(10**6, size=3, replace=False) + 1
        pred_pool = rng.choice(2**40, size=4, replace=False) + 1
        for t in range(num_frames):
            gt_sem = rng.integers(0, num_classes, size=shape)
            gt_sem[rng.random(shape) < 0.1] = ignore_label
            mask = rng.random(shape) < 0.8
            pred_sem = np.where(
                rng.random(shape) < 0.6, gt_sem % num_classes, rng.integers(0, num_classes, shape)
            )
            if unique_pred_ids:
                gt_inst = rng.choice(2**40, size=shape, replace=False) + 1
                pred_inst = rng.choice(2**40, size=shape, replace=False) + 1
                gt_inst[rng.random(shape) < 0.3] = 0
                pred_inst[rng.random(shape) < 0.3] = 0
            else:
                gt_inst = np.where(rng.random(shape) < 0.5, rng.choice(gt_pool, size=shape), 0)
                pred_inst = np.where(rng.random(shape) < 0.5, rng.choice(pred_pool, size=shape), 0)
            frames.append((seq_id, t, gt_sem, gt_inst, pred_sem, pred_inst, mask))
    return frames


def accumulate(frames, **cfg):
    """One STQAccumulator over ``frames`` (each frame's key is its token, :func:`frame_token`)."""
    from lags.evaluation.functional import STQAccumulator

    acc = STQAccumulator(**cfg)
    for frame in frames:
        acc.update(*frame, frame_key=frame_token(*frame[:2]))
    return acc


def frame_token(seq_id: str, frame_idx: int) -> str:
    """The token the tests give frame ``frame_idx`` of ``seq_id`` (as an info file would)."""
    return f'{seq_id}-{frame_idx:02d}'


def assert_results_equal(actual: dict, expected: dict, rel: float = 1e-12) -> None:
    """Every key equal (NaN == NaN), IoU_per_class element-wise."""
    assert set(actual) == set(expected)
    for key, value in expected.items():
        np.testing.assert_allclose(
            np.asarray(actual[key], float), np.asarray(value, float), rtol=rel, atol=0, err_msg=key
        )
