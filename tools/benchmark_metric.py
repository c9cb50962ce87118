"""Speed of ``STQAccumulator.update`` against a plain ``np.unique``-based update, same run.

Synthetic Occ3D-like frames (ground stuff, buildings, moving thing boxes with large track ids,
a spatially coherent visible mask, a prediction with shifted boxes, wrong-class patches, false
positives in free space and relabelled ids). Both updates see the same frames; the script checks
that they give the same numbers, then prints ms per frame and the speed-up.

    python tools/benchmark_metric.py                     # 200 x 200 x 16, 40 frames
    python tools/benchmark_metric.py --frames 100 --region occupied
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Sequence

import numpy as np

from lags.evaluation.functional import STQAccumulator

FREE = 17
THING_CLASSES = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10)  # Occ3D-nuScenes barrier ... truck
GROUND_CLASSES = (11, 13, 14)  # driveable_surface, sidewalk, terrain
STRUCTURE_CLASSES = (15, 16)  # manmade, vegetation


def make_sequence(
    rng: np.random.Generator, shape: Sequence[int], num_frames: int, num_objects: int
) -> list[dict[str, np.ndarray]]:
    """Frames of one synthetic sequence: dicts of (X, Y, Z) arrays as the metric receives them."""
    size_x, size_y, size_z = shape
    x, y, z = np.meshgrid(np.arange(size_x), np.arange(size_y), np.arange(size_z), indexing='ij')
    ground_height = max(1, size_z // 8)
    static = np.full(shape, FREE, np.uint8)
    ground_class = rng.choice(GROUND_CLASSES, size=(size_x // 10 + 1, size_y // 10 + 1))
    static[:, :, :ground_height] = ground_class[x[:, :, :ground_height] // 10, y[:, :, :ground_height] // 10]
    for _ in range(12):  # buildings / vegetation blocks
        x0, y0 = rng.integers(0, size_x - 20), rng.integers(0, size_y - 20)
        w, d, h = rng.integers(5, 20), rng.integers(5, 20), rng.integers(ground_height + 2, size_z)
        static[x0 : x0 + w, y0 : y0 + d, ground_height:h] = rng.choice(STRUCTURE_CLASSES)
    # Camera visibility: a disc around the ego, lower part of the volume (coherent like mask_camera).
    radius = 0.45 * min(size_x, size_y)
    mask = (((x - size_x / 2) ** 2 + (y - size_y / 2) ** 2) < radius**2) & (z < 0.7 * size_z)

    classes = rng.choice(THING_CLASSES, size=num_objects)
    gt_ids = rng.integers(1, 2**40, size=num_objects)
    pred_ids = rng.integers(1, 2**40, size=num_objects)
    starts = rng.uniform(10, [size_x - 20, size_y - 20], size=(num_objects, 2))
    velocity = rng.uniform(-1.5, 1.5, size=(num_objects, 2))
    extent = rng.integers(2, 10, size=(num_objects, 3))
    frames = []
    for t in range(num_frames):
        gt_sem, pred_sem = static.copy(), static.copy()
        gt_inst = np.zeros(shape, np.int64)
        pred_inst = np.zeros(shape, np.int64)
        for k in range(num_objects):
            cx, cy = (starts[k] + t * velocity[k]).astype(int) % [size_x - 12, size_y - 12]
            w, d, h = extent[k]
            h = min(h, size_z - ground_height)
            box = np.s_[cx : cx + w, cy : cy + d, ground_height : ground_height + h]
            gt_sem[box], gt_inst[box] = classes[k], gt_ids[k]
            if rng.random() < 0.1:  # missed object
                continue
            sx, sy = rng.integers(-1, 2, size=2)
            shifted = np.s_[cx + 1 + sx : cx + 1 + sx + w, cy + 1 + sy : cy + 1 + sy + d, box[2]]
            pred_sem[shifted] = classes[k] if rng.random() < 0.8 else rng.choice(THING_CLASSES)
            # Identity switch now and then: the track id changes mid-sequence.
            pred_inst[shifted] = pred_ids[k] + (t > num_frames // 2 and k % 3 == 0)
        for _ in range(3):  # false positives in free space and wrong-class patches
            x0, y0 = rng.integers(0, size_x - 6), rng.integers(0, size_y - 6)
            patch = np.s_[x0 : x0 + 5, y0 : y0 + 5, ground_height : ground_height + 3]
            pred_sem[patch] = rng.choice(THING_CLASSES)
            pred_inst[patch] = rng.integers(1, 2**40)
        frames.append(
            dict(
                gt_sem=gt_sem,
                gt_inst=gt_inst,
                pred_sem=pred_sem,
                pred_inst=pred_inst,
                mask=mask.astype(np.uint8),
            )
        )
    return frames


class UniqueBaseline:
    """The plain approach: np.unique with counts over every voxel of the region, per frame.

    ``pairs='key'`` counts (GT id, predicted id) pairs with np.unique over one int64 key per voxel
    (ids remapped by np.unique first, so large ids are fine); ``pairs='axis0'`` with
    ``np.unique(..., axis=0)`` over the stacked id columns, the most literal version.
    """

    def __init__(self, num_classes: int, free_label: int, ignore_label: int, region: str, pairs: str) -> None:
        self.pairs = pairs
        self.num_classes, self.free_label = num_classes, free_label
        self.ignore_label, self.region = ignore_label, region
        self.confusion = np.zeros(num_classes * num_classes, np.int64)
        self.tubes: dict = {}  # seq -> (gt sizes, pred sizes, intersections)
        self.aq1_sum, self.aq1_tubes = 0.0, 0

    def update(self, seq_id, gt_sem, gt_inst, pred_sem, pred_inst, mask) -> None:
        region = (mask != 0) & (gt_sem != self.ignore_label)
        if self.region == 'occupied':
            region &= gt_sem != self.free_label
        keys, counts = np.unique(
            gt_sem[region].astype(np.int64) * self.num_classes + pred_sem[region], return_counts=True
        )
        self.confusion[keys] += counts
        gt_ids, pred_ids = gt_inst[region], pred_inst[region]
        if self.pairs == 'axis0':
            pairs, counts = np.unique(np.stack([gt_ids, pred_ids], axis=1), axis=0, return_counts=True)
        else:
            gt_unique, gt_index = np.unique(gt_ids, return_inverse=True)
            pred_unique, pred_index = np.unique(pred_ids, return_inverse=True)
            keys, counts = np.unique(gt_index * pred_unique.size + pred_index, return_counts=True)
            pairs = np.stack(
                [gt_unique[keys // pred_unique.size], pred_unique[keys % pred_unique.size]], axis=1
            )
        gt_size, pred_size, inter = self.tubes.setdefault(seq_id, ({}, {}, {}))
        frame_gt: dict = {}
        frame_pred: dict = {}
        frame_inter: dict = {}
        for (g, p), n in zip(pairs.tolist(), counts.tolist()):
            if g:
                frame_gt[g] = frame_gt.get(g, 0) + n
            if p:
                frame_pred[p] = frame_pred.get(p, 0) + n
            if g and p:
                frame_inter[g, p] = n
        for total, frame in ((gt_size, frame_gt), (pred_size, frame_pred), (inter, frame_inter)):
            for key, n in frame.items():
                total[key] = total.get(key, 0) + n
        for (g, p), n in frame_inter.items():
            self.aq1_sum += n * n / (frame_gt[g] + frame_pred[p] - n) / frame_gt[g]
        self.aq1_tubes += len(frame_gt)

    def aq(self) -> float:
        total, tubes = 0.0, 0
        for gt_size, pred_size, inter in self.tubes.values():
            tubes += len(gt_size)
            for (g, p), n in inter.items():
                total += n * n / (gt_size[g] + pred_size[p] - n) / gt_size[g]
        return total / tubes if tubes else math.nan


def main(argv: Sequence[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument('--shape', type=int, nargs=3, default=(200, 200, 16), metavar=('X', 'Y', 'Z'))
    parser.add_argument('--frames', type=int, default=20, help='frames per sequence')
    parser.add_argument('--sequences', type=int, default=2)
    parser.add_argument('--objects', type=int, default=30, help='thing objects per sequence')
    parser.add_argument('--region', choices=('visible', 'occupied'), default='visible')
    parser.add_argument('--seed', type=int, default=0)
    args = parser.parse_args(argv)

    rng = np.random.default_rng(args.seed)
    data = [
        (f'scene-{s}', make_sequence(rng, args.shape, args.frames, args.objects))
        for s in range(args.sequences)
    ]
    ours = STQAccumulator(region=args.region)
    baselines = {
        f'np.unique ({pairs})': UniqueBaseline(
            ours.num_classes, ours.free_label, ours.ignore_label, args.region, pairs
        )
        for pairs in ('key', 'axis0')
    }
    timings = dict.fromkeys(['STQAccumulator.update', *baselines], 0.0)
    for seq_id, frames in data:
        for frame_idx, frame in enumerate(frames):
            start = time.perf_counter()
            ours.update(seq_id, frame_idx, **frame, frame_key=frame_idx)  # no tokens here
            timings['STQAccumulator.update'] += time.perf_counter() - start
            for name, baseline in baselines.items():
                start = time.perf_counter()
                baseline.update(seq_id, **frame)
                timings[name] += time.perf_counter() - start

    result = ours.compute()
    for name, baseline in baselines.items():
        if not np.array_equal(
            ours.state_dict()['confusion_count'], baseline.confusion[baseline.confusion > 0]
        ):
            raise AssertionError(f'confusion matrices differ between STQAccumulator and {name}')
        for key, ref in (('AQ', baseline.aq()), ('AQ_1', baseline.aq1_sum / max(baseline.aq1_tubes, 1))):
            if not math.isclose(result[key], ref, rel_tol=1e-9):
                raise AssertionError(f'{key} differs: STQAccumulator {result[key]} vs {name} {ref}')

    num_frames = args.frames * args.sequences
    ms = {name: 1e3 * t / num_frames for name, t in timings.items()}
    voxels = int(np.prod(args.shape))
    print(
        f'{num_frames} frames of {"x".join(map(str, args.shape))} = {voxels:,} voxels, region={args.region}'
    )
    print(f'{"method":<24}{"ms / frame":>12}{"ours faster by":>16}')
    for name, value in ms.items():
        print(f'{name:<24}{value:>12.2f}{value / ms["STQAccumulator.update"]:>15.1f}x')
    # The headline ratio is against the faster baseline.
    ratio = min(ms[name] for name in baselines) / ms['STQAccumulator.update']
    print(f'speed-up vs the faster np.unique baseline: {ratio:.1f}x (same confusion, AQ and AQ_1)')
    print(f'AQ {result["AQ"]:.4f}  AQ_1 {result["AQ_1"]:.4f}  mIoU {result["mIoU"]:.4f}')
    return dict(ms_per_frame=ms, ratio=ratio)


if __name__ == '__main__':
    main()
