"""Streaming STQ / AQ / AQ_1 / mIoU / IoU for 4D panoptic occupancy tracking.

Definitions: ``docs/metrics.md`` (the paper's section "Evaluation Metrics"). deeplab2 has
STQ for 2D video panoptic segmentation, but not the occupancy conventions this benchmark needs (the
visible region, free space, the TrackOcc "occupied" variant, AQ_1), nor a streaming update that is
fast on 640,000 voxels a frame, so the accumulator is written here.

State (no voxel data; a few bytes per frame):
- one confusion matrix (num_classes x num_classes) over the scored region of every frame;
- per sequence, sparse counts |g| (GT tube sizes), |p| (predicted tube sizes) and |g n p|;
- for AQ_1 (every frame its own tubes), the finished per-frame sum and number of GT tubes, since a
  frame is never split between two accumulators;
- the identity of every frame added, (sequence, frame index) and (sequence, frame key), so that a
  frame added twice -- by :meth:`STQAccumulator.update` or by :meth:`STQAccumulator.merge` -- is an
  error instead of a silently skewed score.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Hashable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

#: ``'visible'``: R = mask & (gt != ignore) -- the paper's corrected metric.
#: ``'occupied'``: R further restricted to gt != free -- TrackOcc's implementation (legacy).
REGIONS = ('visible', 'occupied')

#: The (GT id, predicted id) histogram of a frame is dense (np.bincount over remapped ids) while
#: it has at most this many cells per instance voxel; beyond that (pathological predictions with
#: thousands of ids) it is built by sorting, whose memory does not grow with the id product.
DENSE_PAIR_CELLS_PER_VOXEL = 8

_INT64_MAX = np.iinfo(np.int64).max

#: Keys of :meth:`STQAccumulator.compute`'s result that are scalars.
SCALAR_KEYS = ('STQ', 'AQ', 'STQ_1', 'AQ_1', 'mIoU', 'mIoU_things', 'mIoU_stuff', 'IoU')

#: How many of the frames two accumulators both hold a :meth:`STQAccumulator.merge` error names
#: (the count is always given; a long list would bury the message).
MAX_NAMED_FRAMES = 5


@dataclass
class _FrameCounts:
    """Sparse counts of one frame (what :meth:`STQAccumulator.update` keeps of it)."""

    confusion: np.ndarray  # (C * C,) int64, index gt * C + pred
    gt_ids: list[int]  # ids > 0
    gt_sizes: list[int]
    pred_ids: list[int]  # ids > 0
    pred_sizes: list[int]
    pairs: list[tuple[int, int]]  # (gt id, pred id), both > 0
    pair_sizes: list[int]
    aq1_sum: float  # sum over the frame's GT tubes of 1/|g| sum_p |g n p|^2 / |g u p|
    aq1_tubes: int


class _SequenceCounts:
    """|g|, |p| and |g n p| of one sequence, keyed by (Python int) ids."""

    __slots__ = ('gt', 'pred', 'overlap')

    def __init__(self) -> None:
        self.gt: dict[int, int] = {}
        self.pred: dict[int, int] = {}
        self.overlap: dict[tuple[int, int], int] = {}

    def add(self, gt: dict | Sequence, pred: dict | Sequence, overlap: dict | Sequence) -> None:
        """Adds (key, count) pairs (dict items or zipped sequences) to the three tables."""
        for table, items in ((self.gt, gt), (self.pred, pred), (self.overlap, overlap)):
            get = table.get
            for key, count in items.items() if isinstance(items, dict) else items:
                table[key] = get(key, 0) + count


def _as_key(name: str, value: Any) -> Hashable:
    """A hashable frame / sequence identifier; one-element tensors and numpy scalars become Python
    values (a tensor hashes by identity, so two equal tensors would never be seen as one frame)."""
    if isinstance(value, torch.Tensor | np.ndarray):
        if math.prod(value.shape) != 1:
            raise TypeError(f'{name} must be a hashable scalar, got an array of shape {tuple(value.shape)}')
        value = value.item()
    elif isinstance(value, np.generic):
        value = value.item()
    if value is None:
        raise TypeError(f'{name} must name the frame (e.g. its sample token), got None')
    if not isinstance(value, Hashable):
        raise TypeError(f'{name} must be hashable, got {type(value).__name__}')
    return value


def _to_numpy(name: str, value: Any) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    array = np.asarray(value)
    if array.dtype.kind not in 'iub':
        raise TypeError(f'{name} must hold integers (or booleans for mask), got dtype {array.dtype}')
    if array.dtype.kind == 'b' and name != 'mask':
        raise TypeError(f'{name} must hold integers, got dtype bool')
    return array


def _describe(seq_id: Hashable, frame_idx: int, frame_key: Hashable) -> str:
    """How errors name a frame."""
    return f'frame {frame_idx} of sequence {seq_id!r} (frame_key {frame_key!r})'


class STQAccumulator:
    """Streaming, mergeable 4D-POT metrics (STQ, AQ, STQ_1, AQ_1, mIoU, IoU).

    Args:
        num_classes: number of semantic classes including ``free`` (nuScenes 18, Waymo 16).
        free_label: the class of empty space (nuScenes 17, Waymo 15).
        thing_classes: classes with instances; every other class except ``free`` is stuff.
        ignore_label: GT class that is never scored.
        region: ``'visible'`` (corrected metric, default) or ``'occupied'`` (TrackOcc legacy:
            also drops voxels whose GT is free, which hides false positives in free space).

    A frame is identified by (sequence, frame index) and by (sequence, frame key): adding a frame
    that either identifies again (in :meth:`update`, :meth:`merge` or :meth:`from_state_dict`) is a
    ``ValueError`` naming it, since a frame counted twice skews every score.

    Example::

        acc = STQAccumulator()
        acc.update(scene, frame_idx, gt_sem, gt_inst, pred_sem, pred_inst, mask, frame_key=token)
        acc.merge(other)          # over disjoint frames (e.g. another rank); a shared frame raises
        res = acc.compute()       # floats in [0, 1], NaN where undefined
    """

    def __init__(
        self,
        num_classes: int = 18,
        free_label: int = 17,
        thing_classes: Sequence[int] = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10),
        ignore_label: int = 255,
        region: str = 'visible',
    ) -> None:
        if not isinstance(num_classes, numbers.Integral) or num_classes < 2:
            raise ValueError(f'num_classes must be an integer >= 2, got {num_classes!r}')
        if not 0 <= free_label < num_classes:
            raise ValueError(f'free_label={free_label} is not a class in [0, {num_classes})')
        thing_classes = tuple(int(c) for c in thing_classes)
        bad = [c for c in thing_classes if not 0 <= c < num_classes or c == free_label]
        if bad:
            raise ValueError(
                f'thing_classes {bad} are not classes in [0, {num_classes}) other than '
                f'free_label={free_label}'
            )
        if 0 <= ignore_label < num_classes:
            raise ValueError(f'ignore_label={ignore_label} collides with a class in [0, {num_classes})')
        if region not in REGIONS:
            raise ValueError(f'region must be one of {REGIONS}, got {region!r}')
        self.num_classes = int(num_classes)
        self.free_label = int(free_label)
        self.thing_classes = thing_classes
        self.ignore_label = int(ignore_label)
        self.region = region
        self.stuff_classes = tuple(
            c for c in range(self.num_classes) if c != self.free_label and c not in thing_classes
        )
        self._confusion = np.zeros(self.num_classes * self.num_classes, np.int64)  # gt * C + pred
        # gt * C + pred fits in int16 for any realistic C; saves memory traffic on 640k voxels.
        self._key_dtype = np.int16 if self.num_classes**2 <= np.iinfo(np.int16).max else np.int64
        self._sequences: dict[Hashable, _SequenceCounts] = {}
        self._aq1_sum = 0.0
        self._aq1_tubes = 0
        # Every frame held: (seq_id, frame_idx) -> frame_key and (seq_id, frame_key) -> frame_idx.
        self._key_of: dict[tuple[Hashable, int], Hashable] = {}
        self._index_of: dict[tuple[Hashable, Hashable], int] = {}

    # ------------------------------------------------------------------ configuration
    @property
    def config(self) -> dict:
        """The constructor arguments (two accumulators merge only when these are equal)."""
        return dict(
            num_classes=self.num_classes,
            free_label=self.free_label,
            thing_classes=self.thing_classes,
            ignore_label=self.ignore_label,
            region=self.region,
        )

    @property
    def num_frames(self) -> int:
        """How many frames have been added (directly or by merging)."""
        return len(self._key_of)

    @property
    def frames(self) -> tuple[tuple[Hashable, int, Hashable], ...]:
        """(seq_id, frame_idx, frame_key) of every frame held, in the order they were added."""
        return tuple((seq_id, frame_idx, key) for (seq_id, frame_idx), key in self._key_of.items())

    # ------------------------------------------------------------------ frame identity
    def _held_as(self, seq_id: Hashable, frame_idx: int, frame_key: Hashable) -> tuple | None:
        """The (frame_idx, frame_key) of a held frame with the same index or key, else None."""
        if (seq_id, frame_idx) in self._key_of:
            return frame_idx, self._key_of[seq_id, frame_idx]
        if (seq_id, frame_key) in self._index_of:
            return self._index_of[seq_id, frame_key], frame_key
        return None

    def _check_new(self, seq_id: Hashable, frame_idx: int, frame_key: Hashable) -> None:
        """A ValueError naming the frame when it is already held (by index or by key)."""
        held = self._held_as(seq_id, frame_idx, frame_key)
        if held is not None:
            raise ValueError(
                f'{_describe(seq_id, frame_idx, frame_key)} was already added (as frame {held[0]} '
                f'with frame_key {held[1]!r}): a frame counted twice would skew the scores'
            )

    def _register(self, seq_id: Hashable, frame_idx: int, frame_key: Hashable) -> None:
        """Records a frame as held (after :meth:`_check_new`)."""
        self._check_new(seq_id, frame_idx, frame_key)
        self._key_of[seq_id, frame_idx] = frame_key
        self._index_of[seq_id, frame_key] = frame_idx

    # ------------------------------------------------------------------ streaming
    def update(
        self,
        seq_id: Hashable,
        frame_idx: int,
        gt_sem: np.ndarray | torch.Tensor,
        gt_inst: np.ndarray | torch.Tensor,
        pred_sem: np.ndarray | torch.Tensor,
        pred_inst: np.ndarray | torch.Tensor,
        mask: np.ndarray | torch.Tensor,
        *,
        frame_key: Hashable | None = None,
    ) -> None:
        """Adds one frame.

        Args:
            seq_id: sequence (scene) identifier, any hashable; instance ids are matched within it.
            frame_idx: position of the frame in its sequence. Tubes are unordered sets, so it does
                not enter the numbers; with ``seq_id`` it identifies the frame.
            gt_sem: GT class per voxel, any shape (e.g. (X, Y, Z)), in [0, num_classes) or
                ``ignore_label`` (not scored); checked on the whole grid.
            gt_inst: GT instance id per voxel, same shape, 0 = none, unique within the sequence.
            pred_sem: predicted class per voxel, same shape, in [0, num_classes) on the whole grid.
            pred_inst: predicted track id per voxel, same shape, 0 = none; any non-negative
                integers (they are remapped per frame, so large or sparse ids cost nothing).
            mask: visible region (Occ3D ``mask_camera``), same shape, bool or 0/1.
            frame_key: keyword only: a second name of the frame within its sequence, e.g. its sample
                token (any hashable); None (default): the frame index itself, so a frame is then
                identified by (seq_id, frame_idx) alone. The registered metric and the offline tools
                always pass the token.

        Raises:
            ValueError: the frame is already held -- the same (seq_id, frame_idx) or the same
                (seq_id, frame_key) -- or its arrays are out of range (the frame is named; nothing
                is added).
            TypeError: a non-integer array, frame_idx or an unhashable / None key.
        """
        seq_id = _as_key('seq_id', seq_id)
        if not isinstance(frame_idx, numbers.Integral) or isinstance(frame_idx, bool):
            raise TypeError(f'frame_idx must be an integer, got {frame_idx!r}')
        frame_idx = int(frame_idx)
        frame_key = _as_key('frame_key', frame_idx if frame_key is None else frame_key)
        self._check_new(seq_id, frame_idx, frame_key)  # before the counting: fail fast
        where = _describe(seq_id, frame_idx, frame_key)
        arrays = {}
        for name, value in (
            ('gt_sem', gt_sem),
            ('gt_inst', gt_inst),
            ('pred_sem', pred_sem),
            ('pred_inst', pred_inst),
            ('mask', mask),
        ):
            try:
                arrays[name] = _to_numpy(name, value)
            except TypeError as error:
                raise TypeError(f'{where}: {error}') from None
        shapes = {name: array.shape for name, array in arrays.items()}
        if len(set(shapes.values())) != 1:
            raise ValueError(f'{where}: all inputs must have the same shape, got {shapes}')
        counts = self._count_frame(where, **{name: a.reshape(-1) for name, a in arrays.items()})
        self._register(seq_id, frame_idx, frame_key)
        self._add(seq_id, counts)

    def _count_frame(
        self,
        where: str,
        gt_sem: np.ndarray,
        gt_inst: np.ndarray,
        pred_sem: np.ndarray,
        pred_inst: np.ndarray,
        mask: np.ndarray,
    ) -> _FrameCounts:
        """Sparse counts of one flattened frame (all arrays (N,))."""
        num_classes = self.num_classes
        self._check_classes(where, gt_sem, pred_sem)
        # The scored region R; every count below is a bincount over R's voxels only.
        region = gt_sem != self.ignore_label
        region &= mask if mask.dtype == bool else mask != 0
        if self.region == 'occupied':
            region &= gt_sem != self.free_label
        # Combined class key in the smallest dtype (less memory traffic), compressed to R.
        class_key = gt_sem.astype(self._key_dtype)
        class_key *= num_classes
        class_key += pred_sem
        confusion = np.bincount(class_key[region], minlength=num_classes * num_classes)

        # Instance voxels are few: find them on the grid, then gather only those.
        instance_voxels = gt_inst != 0
        instance_voxels |= pred_inst != 0
        instance_voxels &= region
        instance_voxels = np.flatnonzero(instance_voxels)
        gt_inst = gt_inst[instance_voxels]
        pred_inst = pred_inst[instance_voxels]
        for name, values in (('gt_inst', gt_inst), ('pred_inst', pred_inst)):
            if values.size and (int(values.min()) < 0 or int(values.max()) > _INT64_MAX):
                bad = int(values.min()) if int(values.min()) < 0 else int(values.max())
                raise ValueError(f'{where}: {name} has id {bad}; ids must be in [0, 2**63)')
        # Remap the (arbitrary, possibly huge) ids of this frame to 0..n-1.
        gt_ids, gt_index = np.unique(gt_inst, return_inverse=True)
        pred_ids, pred_index = np.unique(pred_inst, return_inverse=True)
        gt_sizes = np.bincount(gt_index, minlength=gt_ids.size)
        pred_sizes = np.bincount(pred_index, minlength=pred_ids.size)
        num_pred = pred_ids.size
        pair_key = gt_index.astype(np.int64) * num_pred + pred_index
        if gt_ids.size * num_pred <= DENSE_PAIR_CELLS_PER_VOXEL * pair_key.size + 1:
            histogram = np.bincount(pair_key, minlength=gt_ids.size * num_pred)
            pair_key = np.flatnonzero(histogram)
            pair_sizes = histogram[pair_key]
        else:
            pair_key, pair_sizes = np.unique(pair_key, return_counts=True)
        pair_gt, pair_pred = np.divmod(pair_key, num_pred)
        # Id 0 is "no instance": it is neither a tube nor part of an intersection.
        gt_keep = gt_ids != 0
        pred_keep = pred_ids != 0
        pair_keep = gt_keep[pair_gt] & pred_keep[pair_pred]
        pair_gt, pair_pred, pair_sizes = pair_gt[pair_keep], pair_pred[pair_keep], pair_sizes[pair_keep]

        # AQ_1: the tubes of this frame are complete now.
        g = gt_sizes[pair_gt].astype(np.float64)
        inter = pair_sizes.astype(np.float64)
        union = g + pred_sizes[pair_pred] - inter
        aq1_sum = float(np.sum(inter * inter / (union * g)))

        gt_id_list = gt_ids.tolist()
        pred_id_list = pred_ids.tolist()
        return _FrameCounts(
            confusion=confusion,
            gt_ids=gt_ids[gt_keep].tolist(),
            gt_sizes=gt_sizes[gt_keep].tolist(),
            pred_ids=pred_ids[pred_keep].tolist(),
            pred_sizes=pred_sizes[pred_keep].tolist(),
            pairs=[(gt_id_list[i], pred_id_list[j]) for i, j in zip(pair_gt.tolist(), pair_pred.tolist())],
            pair_sizes=pair_sizes.tolist(),
            aq1_sum=aq1_sum,
            aq1_tubes=int(np.count_nonzero(gt_keep)),
        )

    def _check_classes(self, where: str, gt_sem: np.ndarray, pred_sem: np.ndarray) -> None:
        """pred_sem in [0, C) and gt_sem in [0, C) or ignore_label, on the whole grid (min/max are
        cheap; the exact search for the culprit runs only when they fail)."""
        num_classes = self.num_classes
        if pred_sem.size and (int(pred_sem.min()) < 0 or int(pred_sem.max()) >= num_classes):
            bad = int(pred_sem[(pred_sem < 0) | (pred_sem >= num_classes)][0])
            raise ValueError(f'{where}: pred_sem has class {bad}, outside [0, {num_classes})')
        if gt_sem.size and (int(gt_sem.min()) < 0 or int(gt_sem.max()) >= num_classes):
            invalid = (gt_sem < 0) | (gt_sem >= num_classes)
            invalid &= gt_sem != self.ignore_label
            if invalid.any():
                bad = int(gt_sem[invalid][0])
                raise ValueError(
                    f'{where}: gt_sem has class {bad}, neither in [0, {num_classes}) nor '
                    f'ignore_label={self.ignore_label}'
                )

    def _add(self, seq_id: Hashable, counts: _FrameCounts) -> None:
        self._confusion += counts.confusion
        sequence = self._sequences.get(seq_id)
        if sequence is None:
            sequence = self._sequences[seq_id] = _SequenceCounts()
        sequence.add(
            zip(counts.gt_ids, counts.gt_sizes),
            zip(counts.pred_ids, counts.pred_sizes),
            zip(counts.pairs, counts.pair_sizes),
        )
        self._aq1_sum += counts.aq1_sum
        self._aq1_tubes += counts.aq1_tubes

    # ------------------------------------------------------------------ combining
    def merge(self, other: STQAccumulator) -> STQAccumulator:
        """Adds ``other`` (counted over frames disjoint from ours) in place; returns self.

        A sequence may be split between the two (tubes are sums of per-frame counts).

        Raises:
            ValueError: the settings differ, or a frame is held by both (same (seq_id, frame_idx)
                or same (seq_id, frame_key)); the error counts them and names the first few.
                Nothing is merged then.
        """
        if not isinstance(other, STQAccumulator):
            raise TypeError(f'can only merge an STQAccumulator, got {type(other).__name__}')
        mine, theirs = self.config, other.config
        differ = {k: (mine[k], theirs[k]) for k in mine if mine[k] != theirs[k]}
        if differ:
            raise ValueError(f'cannot merge accumulators with different settings (ours, theirs): {differ}')
        shared = [(frame, self._held_as(*frame)) for frame in other.frames]
        shared = [(frame, held) for frame, held in shared if held is not None]
        if shared:
            named = '; '.join(
                f'{_describe(*frame)} (ours: frame {held[0]} with frame_key {held[1]!r})'
                for frame, held in shared[:MAX_NAMED_FRAMES]
            )
            raise ValueError(
                f'cannot merge: {len(shared)} frame(s) are held by both accumulators and would count '
                f'twice: {named}' + (' ...' if len(shared) > MAX_NAMED_FRAMES else '')
            )
        for frame in other.frames:
            self._register(*frame)
        self._confusion += other._confusion
        for seq_id, counts in other._sequences.items():
            sequence = self._sequences.get(seq_id)
            if sequence is None:
                sequence = self._sequences[seq_id] = _SequenceCounts()
            sequence.add(counts.gt, counts.pred, counts.overlap)
        self._aq1_sum += other._aq1_sum
        self._aq1_tubes += other._aq1_tubes
        return self

    def state_dict(self) -> dict:
        """The counts as a small picklable dict of numpy arrays (no voxel data).

        This is what ranks of a distributed evaluation exchange; :meth:`from_state_dict` inverts it.
        """
        nonzero = np.flatnonzero(self._confusion)
        sequences = []
        for seq_id, counts in self._sequences.items():
            pairs = np.array(list(counts.overlap), np.int64).reshape(-1, 2)
            sequences.append(
                dict(
                    seq_id=seq_id,
                    gt=np.array([list(counts.gt), list(counts.gt.values())], np.int64).reshape(2, -1),
                    pred=np.array([list(counts.pred), list(counts.pred.values())], np.int64).reshape(2, -1),
                    overlap=np.concatenate(
                        [pairs.T, np.array([list(counts.overlap.values())], np.int64).reshape(1, -1)]
                    ),
                )
            )
        return dict(
            config=self.config,
            confusion_index=nonzero,
            confusion_count=self._confusion[nonzero],
            sequences=sequences,
            aq1_sum=self._aq1_sum,
            aq1_tubes=self._aq1_tubes,
            num_frames=self.num_frames,
            frames=list(self.frames),  # (seq_id, frame_idx, frame_key): a merge checks them
        )

    @classmethod
    def from_state_dict(cls, state: dict) -> STQAccumulator:
        """Rebuilds an accumulator from :meth:`state_dict`.

        Raises:
            KeyError: a key of the state is missing (``frames`` included: without it the frames
                could not be checked for duplicates).
            ValueError: the state lists a frame twice, or ``num_frames`` disagrees with ``frames``.
        """
        missing = [
            k
            for k in (
                'config',
                'confusion_index',
                'confusion_count',
                'sequences',
                'aq1_sum',
                'aq1_tubes',
                'frames',
            )
            if k not in state
        ]
        if missing:
            raise KeyError(f'STQAccumulator state is missing {missing}')
        frames = [tuple(frame) for frame in state['frames']]
        if 'num_frames' in state and int(state['num_frames']) != len(frames):
            raise ValueError(
                f'STQAccumulator state has num_frames={state["num_frames"]} but lists {len(frames)} frames'
            )
        acc = cls(**state['config'])
        for seq_id, frame_idx, frame_key in frames:
            acc._register(seq_id, int(frame_idx), frame_key)
        acc._confusion[state['confusion_index']] += state['confusion_count']
        for entry in state['sequences']:
            sequence = acc._sequences.setdefault(entry['seq_id'], _SequenceCounts())
            gt, pred, overlap = entry['gt'].tolist(), entry['pred'].tolist(), entry['overlap'].tolist()
            sequence.add(zip(*gt), zip(*pred), zip(zip(overlap[0], overlap[1]), overlap[2]))
        acc._aq1_sum = float(state['aq1_sum'])
        acc._aq1_tubes = int(state['aq1_tubes'])
        return acc

    # ------------------------------------------------------------------ results
    def compute(self) -> dict:
        """Metrics over everything added so far.

        Returns:
            dict of floats in [0, 1] (NaN where undefined): STQ, AQ, STQ_1, AQ_1, mIoU,
            mIoU_things, mIoU_stuff, IoU (binary occupied vs free), and IoU_per_class, a list of
            num_classes floats indexed by class id (NaN for ``free`` and for classes neither in
            the GT nor predicted in the scored region).
        """
        num_classes = self.num_classes
        confusion = self._confusion.reshape(num_classes, num_classes)  # rows GT, columns prediction
        tp = np.diag(confusion).astype(np.float64)
        union = confusion.sum(axis=1) + confusion.sum(axis=0) - tp
        with np.errstate(invalid='ignore', divide='ignore'):
            iou = np.where(union > 0, tp / union, np.nan)
        iou[self.free_label] = np.nan

        def mean_of(classes: Sequence[int]) -> float:
            values = iou[list(classes)]
            values = values[~np.isnan(values)]
            return float(values.mean()) if values.size else math.nan

        occupied = np.ones(num_classes, bool)
        occupied[self.free_label] = False
        geo_tp = confusion[np.ix_(occupied, occupied)].sum()
        geo_union = (
            geo_tp
            + confusion[np.ix_(~occupied, occupied)].sum()
            + confusion[np.ix_(occupied, ~occupied)].sum()
        )
        geometry_iou = float(geo_tp / geo_union) if geo_union > 0 else math.nan

        aq_sum, aq_tubes = 0.0, 0
        for counts in self._sequences.values():
            aq_tubes += len(counts.gt)
            if not counts.overlap:
                continue
            pairs = np.array(list(counts.overlap), np.int64).reshape(-1, 2)
            inter = np.fromiter(counts.overlap.values(), np.float64, len(counts.overlap))
            g = np.array([counts.gt[i] for i in pairs[:, 0].tolist()], np.float64)
            p = np.array([counts.pred[j] for j in pairs[:, 1].tolist()], np.float64)
            aq_sum += float(np.sum(inter * inter / ((g + p - inter) * g)))
        aq = aq_sum / aq_tubes if aq_tubes else math.nan
        aq_1 = self._aq1_sum / self._aq1_tubes if self._aq1_tubes else math.nan

        miou = mean_of([c for c in range(num_classes) if c != self.free_label])
        return dict(
            STQ=math.sqrt(miou * aq),
            AQ=aq,
            STQ_1=math.sqrt(miou * aq_1),
            AQ_1=aq_1,
            mIoU=miou,
            mIoU_things=mean_of(self.thing_classes),
            mIoU_stuff=mean_of(self.stuff_classes),
            IoU=geometry_iou,
            IoU_per_class=[float(v) for v in iou],
        )
