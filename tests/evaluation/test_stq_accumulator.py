"""STQAccumulator: the reference values of docs/metrics.md, hand-computed cases, invariances, and agreement
with a deliberately simple per-voxel reference written with plain Python dictionaries."""

from __future__ import annotations

import math
import pickle
from collections import defaultdict

import numpy as np
import pytest
import torch

from lags.evaluation.functional import STQAccumulator

from .helpers import SMALL_CFG, accumulate, assert_results_equal, random_frames

CAR, TRUCK, ROAD, FREE = 4, 10, 11, 17


def _single_frame(gt_sem, gt_inst, pred_sem, pred_inst, mask=None, shape=None, **cfg):
    arrays = [np.asarray(a) for a in (gt_sem, gt_inst, pred_sem, pred_inst)]
    mask = np.ones(arrays[0].shape, bool) if mask is None else np.asarray(mask)
    if shape is not None:
        arrays = [a.reshape(shape) for a in arrays]
        mask = mask.reshape(shape)
    acc = STQAccumulator(**cfg)
    acc.update('scene', 0, *arrays, mask, frame_key='tok')
    return acc.compute()


# ---------------------------------------------------------------- the plain reference
def reference_metrics(frames, num_classes, free_label, thing_classes, ignore_label, region):
    """Per-voxel loops and dicts, straight from docs/metrics.md (slow, obviously right)."""
    confusion = defaultdict(int)
    tube_gt, tube_pred, tube_inter = defaultdict(int), defaultdict(int), defaultdict(int)
    single_gt, single_pred, single_inter = defaultdict(int), defaultdict(int), defaultdict(int)
    for seq, frame, gt_sem, gt_inst, pred_sem, pred_inst, mask in frames:
        for g_sem, g_id, p_sem, p_id, m in zip(
            gt_sem.ravel().tolist(),
            gt_inst.ravel().tolist(),
            pred_sem.ravel().tolist(),
            pred_inst.ravel().tolist(),
            mask.ravel().tolist(),
        ):
            if not m or g_sem == ignore_label or (region == 'occupied' and g_sem == free_label):
                continue
            confusion[g_sem, p_sem] += 1
            if g_id:
                tube_gt[seq, g_id] += 1
                single_gt[seq, frame, g_id] += 1
            if p_id:
                tube_pred[seq, p_id] += 1
                single_pred[seq, frame, p_id] += 1
            if g_id and p_id:
                tube_inter[(seq, g_id), (seq, p_id)] += 1
                single_inter[(seq, frame, g_id), (seq, frame, p_id)] += 1

    def iou(tp, fp, fn):
        return tp / (tp + fp + fn) if tp + fp + fn else math.nan

    per_class = []
    for c in range(num_classes):
        tp = confusion[c, c]
        fp = sum(n for (g, p), n in confusion.items() if p == c and g != c)
        fn = sum(n for (g, p), n in confusion.items() if g == c and p != c)
        per_class.append(math.nan if c == free_label else iou(tp, fp, fn))

    def mean(classes):
        values = [per_class[c] for c in classes if not math.isnan(per_class[c])]
        return sum(values) / len(values) if values else math.nan

    def aq(gt, pred, inter):
        if not gt:
            return math.nan
        total = 0.0
        for (g, p), n in inter.items():
            total += n * n / (gt[g] + pred[p] - n) / gt[g]
        return total / len(gt)

    occupied = [(g != free_label, p != free_label, n) for (g, p), n in confusion.items()]
    geo = iou(
        sum(n for g, p, n in occupied if g and p),
        sum(n for g, p, n in occupied if not g and p),
        sum(n for g, p, n in occupied if g and not p),
    )
    stuff = [c for c in range(num_classes) if c != free_label and c not in thing_classes]
    miou = mean([c for c in range(num_classes) if c != free_label])
    aq_tubes, aq_single = aq(tube_gt, tube_pred, tube_inter), aq(single_gt, single_pred, single_inter)
    return dict(
        STQ=math.sqrt(miou * aq_tubes),
        AQ=aq_tubes,
        STQ_1=math.sqrt(miou * aq_single),
        AQ_1=aq_single,
        mIoU=miou,
        mIoU_things=mean(thing_classes),
        mIoU_stuff=mean(stuff),
        IoU=geo,
        IoU_per_class=per_class,
    )


# ---------------------------------------------------------------- oracle values (docs/metrics.md)
@pytest.mark.parametrize(
    'pred_ids, expected_aq',
    [
        ([1, 1, 1, 1, 1], 1.0),
        ([1, 1, 2, 2, 2], 0.52),
        ([1, 2, 2, 2, 2], 0.68),
        ([1, 2, 3, 4, 5], 0.2),
        ([1, 2, 1, 2, 2], 0.52),
    ],
)
@pytest.mark.parametrize('shape', [(5,), (1, 5, 1)])
def test_deeplab2_oracle_values(pred_ids, expected_aq, shape):
    res = _single_frame([CAR] * 5, [1] * 5, [CAR] * 5, pred_ids, shape=shape)
    assert res['AQ'] == pytest.approx(expected_aq, abs=1e-12)
    assert res['AQ_1'] == pytest.approx(expected_aq, abs=1e-12)  # one frame: tubes = instances
    assert res['mIoU'] == 1.0 and res['mIoU_things'] == 1.0 and math.isnan(res['mIoU_stuff'])
    assert res['STQ'] == pytest.approx(math.sqrt(expected_aq), abs=1e-12)


def test_worked_legacy_case_visible_vs_occupied():
    gt_sem, gt_inst = [CAR, CAR, FREE, FREE], [1, 1, 0, 0]
    pred_sem, pred_inst = [CAR] * 4, [1] * 4
    visible = _single_frame(gt_sem, gt_inst, pred_sem, pred_inst, region='visible')
    occupied = _single_frame(gt_sem, gt_inst, pred_sem, pred_inst, region='occupied')
    assert visible['AQ'] == pytest.approx(0.5) and occupied['AQ'] == 1.0
    # The same bleeding is a false positive for car and for occupancy only in the visible region.
    assert visible['IoU_per_class'][CAR] == pytest.approx(0.5) and occupied['IoU_per_class'][CAR] == 1.0
    assert visible['IoU'] == pytest.approx(0.5) and occupied['IoU'] == 1.0


def test_hand_computed_miou_things_stuff_and_geometry():
    # GT  car car road road free free ; pred car truck road road road free
    res = _single_frame(
        [CAR, CAR, ROAD, ROAD, FREE, FREE], [0] * 6, [CAR, TRUCK, ROAD, ROAD, ROAD, FREE], [0] * 6
    )
    assert res['IoU_per_class'][CAR] == pytest.approx(0.5)
    assert res['IoU_per_class'][TRUCK] == 0.0  # only hallucinated: counts as 0
    assert res['IoU_per_class'][ROAD] == pytest.approx(2 / 3)
    assert math.isnan(res['IoU_per_class'][0]) and math.isnan(res['IoU_per_class'][FREE])  # unseen, free
    assert len(res['IoU_per_class']) == 18
    assert res['mIoU'] == pytest.approx((0.5 + 0 + 2 / 3) / 3)
    assert res['mIoU_things'] == pytest.approx(0.25)
    assert res['mIoU_stuff'] == pytest.approx(2 / 3)
    assert res['IoU'] == pytest.approx(4 / 5)  # 4 occupied hits, 1 free voxel predicted occupied


def test_tubes_span_frames_but_single_frame_instances_do_not():
    # One GT object over two frames, predicted perfectly per frame but with a new id in frame 1.
    acc = STQAccumulator()
    acc.update(
        's', 0, np.full(2, CAR), np.full(2, 7), np.full(2, CAR), np.full(2, 5), np.ones(2, bool), frame_key=0
    )
    acc.update(
        's', 1, np.full(2, CAR), np.full(2, 7), np.full(2, CAR), np.full(2, 6), np.ones(2, bool), frame_key=1
    )
    res = acc.compute()
    assert res['AQ'] == pytest.approx(0.5)  # |g| = 4: (2 * 2/4 + 2 * 2/4) / 4
    assert res['AQ_1'] == 1.0
    # The same ids in another sequence are another object.
    acc.update(
        't', 0, np.full(2, CAR), np.full(2, 7), np.full(2, CAR), np.full(2, 5), np.ones(2, bool), frame_key=0
    )
    assert acc.compute()['AQ'] == pytest.approx((0.5 + 1.0) / 2)


def test_aq_is_nan_without_gt_tubes():
    res = _single_frame([CAR, ROAD], [0, 0], [CAR, ROAD], [3, 3])
    assert math.isnan(res['AQ']) and math.isnan(res['AQ_1'])
    assert math.isnan(res['STQ']) and math.isnan(res['STQ_1'])
    assert res['mIoU'] == 1.0
    empty = STQAccumulator().compute()
    assert all(math.isnan(empty[k]) for k in ('STQ', 'AQ', 'mIoU', 'IoU'))


def test_a_frame_with_nothing_visible_or_no_voxels_changes_nothing():
    frames = random_frames(np.random.default_rng(2), num_sequences=1, num_frames=2)
    acc = accumulate(frames, **SMALL_CFG)
    before = acc.compute()
    seq, _, gs, gi, ps, pi, m = frames[0]
    acc.update(seq, 7, gs, gi, ps, pi, np.zeros_like(m), frame_key='t7')
    acc.update(seq, 8, *(np.zeros(0, int) for _ in range(5)), frame_key='t8')
    assert_results_equal(acc.compute(), before)
    assert acc.num_frames == 4


# ---------------------------------------------------------------- agreement with the reference
@pytest.mark.parametrize('region', ['visible', 'occupied'])
@pytest.mark.parametrize('unique_pred_ids', [False, True])
def test_agrees_with_plain_python_reference(region, unique_pred_ids):
    frames = random_frames(np.random.default_rng(3), unique_pred_ids=unique_pred_ids)
    actual = accumulate(frames, **SMALL_CFG, region=region).compute()
    expected = reference_metrics(frames, **SMALL_CFG, region=region)
    assert not math.isnan(expected['AQ']) and 0 < expected['AQ'] < 1
    assert_results_equal(actual, expected, rel=1e-12)


def test_agrees_with_reference_with_nuscenes_defaults_and_uint8_labels():
    frames = random_frames(np.random.default_rng(4), num_classes=18)
    frames = [
        (s, t, gs.astype(np.uint8), gi, ps.astype(np.uint8), pi, m.astype(np.uint8))
        for s, t, gs, gi, ps, pi, m in frames
    ]
    defaults = dict(num_classes=18, free_label=17, thing_classes=tuple(range(1, 11)), ignore_label=255)
    assert_results_equal(
        accumulate(frames).compute(), reference_metrics(frames, **defaults, region='visible')
    )


def test_torch_inputs_match_numpy():
    frames = random_frames(np.random.default_rng(5), num_sequences=1, num_frames=2)
    as_torch = [(s, t, *(torch.from_numpy(np.asarray(a)) for a in arrays)) for s, t, *arrays in frames]
    assert_results_equal(
        accumulate(as_torch, **SMALL_CFG).compute(), accumulate(frames, **SMALL_CFG).compute()
    )


# ---------------------------------------------------------------- invariances
def test_renaming_predicted_ids_by_any_bijection_changes_nothing():
    rng = np.random.default_rng(6)
    frames = random_frames(rng)
    renamed = []
    mappings = {}
    for seq, t, gs, gi, ps, pi, m in frames:
        # One bijection per sequence (ids are matched within a sequence), onto huge ids; 0 stays 0.
        mapping = mappings.setdefault(seq, {})
        for old in np.unique(pi[pi > 0]).tolist():
            mapping.setdefault(old, int(rng.integers(2**50, 2**62)))
        renamed.append((seq, t, gs, gi, ps, np.vectorize(lambda i, mp=mapping: mp.get(i, 0))(pi), m))
    assert_results_equal(
        accumulate(renamed, **SMALL_CFG).compute(), accumulate(frames, **SMALL_CFG).compute()
    )
    # A non-bijective renaming (two tracks merged) must change AQ: the test above can fail.
    merged = [(s, t, gs, gi, ps, np.where(pi > 0, 1, 0), m) for s, t, gs, gi, ps, pi, m in frames]
    assert accumulate(merged, **SMALL_CFG).compute()['AQ'] != accumulate(frames, **SMALL_CFG).compute()['AQ']


@pytest.mark.parametrize('region', ['visible', 'occupied'])
def test_split_between_accumulators_and_merged_equals_one(region):
    frames = random_frames(np.random.default_rng(7))
    whole = accumulate(frames, **SMALL_CFG, region=region)
    # Alternate frames: every sequence is split across the two "ranks".
    first = accumulate(frames[0::2], **SMALL_CFG, region=region)
    second = accumulate(frames[1::2], **SMALL_CFG, region=region)
    assert first.merge(second) is first
    assert first.num_frames == whole.num_frames == len(frames)
    assert_results_equal(first.compute(), whole.compute(), rel=1e-12)
    # The exchanged state (what ranks send) survives pickling.
    restored = STQAccumulator.from_state_dict(pickle.loads(pickle.dumps(whole.state_dict())))
    assert_results_equal(restored.compute(), whole.compute(), rel=1e-12)


def test_frame_order_within_a_sequence_does_not_matter():
    frames = random_frames(np.random.default_rng(8))
    shuffled = [frames[i] for i in np.random.default_rng(9).permutation(len(frames))]
    assert_results_equal(
        accumulate(shuffled, **SMALL_CFG).compute(), accumulate(frames, **SMALL_CFG).compute()
    )


@pytest.mark.parametrize('region', ['visible', 'occupied'])
def test_ignored_and_invisible_voxels_change_nothing(region):
    rng = np.random.default_rng(10)
    frames = random_frames(rng)
    scrambled = []
    for s, t, gs, gi, ps, pi, m in frames:
        unscored = (gs == 255) | ~m
        if region == 'occupied':
            unscored |= gs == SMALL_CFG['free_label']
        ps2 = np.where(unscored, rng.integers(0, 6, gs.shape), ps)
        pi2 = np.where(unscored, rng.integers(1, 2**40, gs.shape), pi)
        gi2 = np.where(unscored, rng.integers(1, 2**40, gs.shape), gi)
        scrambled.append((s, t, gs, gi2, ps2, pi2, m))
    base = accumulate(frames, **SMALL_CFG, region=region).compute()
    assert_results_equal(accumulate(scrambled, **SMALL_CFG, region=region).compute(), base)
    # The same scrambling with every voxel scored does change the result (the test can fail).
    visible = [
        (s, t, np.where(gs == 255, 0, gs), gi2, ps2, pi2, np.ones_like(m))
        for s, t, gs, gi2, ps2, pi2, m in scrambled
    ]
    assert accumulate(visible, **SMALL_CFG, region=region).compute()['AQ'] != base['AQ']


# ---------------------------------------------------------------- bad input
def _args(n=4, **override):
    args = dict(
        gt_sem=np.full(n, CAR),
        gt_inst=np.ones(n, int),
        pred_sem=np.full(n, CAR),
        pred_inst=np.ones(n, int),
        mask=np.ones(n, bool),
    )
    args.update(override)
    return args


@pytest.mark.parametrize(
    'override, error, match',
    [
        (dict(pred_sem=np.full(3, CAR)), ValueError, r'same shape.*pred_sem.*\(3,\)'),
        (dict(pred_sem=np.array([CAR, 18, CAR, CAR])), ValueError, r'pred_sem has class 18'),
        (dict(gt_sem=np.array([CAR, 30, CAR, CAR])), ValueError, r'gt_sem has class 30'),
        (dict(pred_inst=np.array([1, -2, 1, 1])), ValueError, r'pred_inst has id -2'),
        (dict(gt_inst=np.array([1, 2**64 - 1, 1, 1], np.uint64)), ValueError, r'gt_inst has id'),
        (dict(pred_sem=np.full(4, 4.0)), TypeError, r'pred_sem must hold integers'),
        (dict(gt_inst=np.ones(4, bool)), TypeError, r'gt_inst must hold integers'),
    ],
)
def test_bad_frames_raise_naming_the_input(override, error, match):
    with pytest.raises(error, match=match) as info:
        STQAccumulator().update('scene-9', 3, **_args(**override), frame_key='tok3')
    assert "frame 3 of sequence 'scene-9'" in str(info.value)


def test_ignore_label_in_gt_is_not_an_error():
    res = _single_frame([CAR, 255], [1, 5], [CAR, CAR], [1, 1])
    assert res['AQ'] == 1.0 and res['mIoU'] == 1.0


@pytest.mark.parametrize(
    'kwargs, match',
    [
        (dict(region='legacy'), 'region must be one of'),
        (dict(free_label=18), 'free_label=18'),
        (dict(thing_classes=(1, 17)), r'thing_classes \[17\]'),
        (dict(ignore_label=3), 'ignore_label=3 collides'),
    ],
)
def test_bad_settings_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        STQAccumulator(**kwargs)


def test_merge_refuses_other_settings():
    with pytest.raises(ValueError, match='region'):
        STQAccumulator().merge(STQAccumulator(region='occupied'))
    with pytest.raises(TypeError, match='STQAccumulator'):
        STQAccumulator().merge({})


# ---------------------------------------------------------------- frame identity (no frame twice)
def _oracle_frame():
    """docs/metrics.md's [1, 1, 2, 2, 2] case: one GT car of 5 voxels, split over two tracks; AQ 0.52."""
    return np.full(5, CAR), np.ones(5, int), np.full(5, CAR), np.array([1, 1, 2, 2, 2]), np.ones(5, bool)


def test_updating_the_same_frame_twice_is_an_error_naming_it_and_changes_nothing():
    acc = STQAccumulator()
    acc.update('scene-1', 3, *_oracle_frame(), frame_key='tok-3')
    assert acc.compute()['AQ'] == pytest.approx(0.52)
    with pytest.raises(
        ValueError, match=r"frame 3 of sequence 'scene-1' \(frame_key 'tok-3'\) was already added"
    ):
        acc.update('scene-1', 3, *_oracle_frame(), frame_key='tok-3')
    # The same position under another token, or the same token at another position, is the same
    # frame listed twice too.
    with pytest.raises(
        ValueError, match=r"frame 3 .*'other-token'.* already added \(as frame 3 with frame_key 'tok-3'\)"
    ):
        acc.update('scene-1', 3, *_oracle_frame(), frame_key='other-token')
    with pytest.raises(ValueError, match=r"frame 9 .* already added \(as frame 3 with frame_key 'tok-3'\)"):
        acc.update('scene-1', 9, *_oracle_frame(), frame_key='tok-3')
    assert acc.num_frames == 1 and acc.frames == (('scene-1', 3, 'tok-3'),)
    assert acc.compute()['AQ'] == pytest.approx(0.52)
    # Index and key are per sequence: the same ones in another sequence are another frame.
    acc.update('scene-2', 3, *_oracle_frame(), frame_key='tok-3')
    assert acc.num_frames == 2


def test_a_rejected_frame_is_not_held():
    acc = STQAccumulator()
    bad = list(_oracle_frame())
    bad[2] = np.full(5, 99)  # pred_sem out of range
    with pytest.raises(ValueError, match='pred_sem has class 99'):
        acc.update('s', 0, *bad, frame_key='t0')
    acc.update('s', 0, *_oracle_frame(), frame_key='t0')  # not "already added"
    assert acc.frames == (('s', 0, 't0'),)


def test_frame_keys_are_compared_by_value():
    acc = STQAccumulator()
    acc.update(np.str_('s'), np.int64(0), *_oracle_frame(), frame_key=torch.tensor(7))
    assert acc.frames == (('s', 0, 7),)
    with pytest.raises(ValueError, match='already added'):
        acc.update('s', 1, *_oracle_frame(), frame_key=np.int32(7))


@pytest.mark.parametrize(
    'frame_key, match',
    [([1], 'frame_key must be hashable'), (np.zeros(2), 'shape')],
)
def test_bad_frame_keys_raise(frame_key, match):
    with pytest.raises(TypeError, match=match):
        STQAccumulator().update('s', 0, *_oracle_frame(), frame_key=frame_key)


def test_without_a_frame_key_the_frame_index_identifies_the_frame():
    acc = STQAccumulator()
    acc.update('s', 0, *_oracle_frame())  # the contract's positional call
    with pytest.raises(ValueError, match="frame 0 of sequence 's' .*was already added"):
        acc.update('s', 0, *_oracle_frame())
    acc.update('s', 1, *_oracle_frame())
    acc.update('t', 0, *_oracle_frame())
    assert acc.num_frames == 3


def test_merging_accumulators_that_share_a_frame_is_an_error_naming_it():
    frames = random_frames(np.random.default_rng(11), num_sequences=2, num_frames=3)
    first = accumulate(frames[:4], **SMALL_CFG)
    second = accumulate(frames[3:], **SMALL_CFG)  # frames[3] is in both
    before = first.compute()
    with pytest.raises(
        ValueError,
        match=r"cannot merge: 1 frame\(s\) are held by both .*frame 0 of sequence 'scene-1' "
        r"\(frame_key 'scene-1-00'\)",
    ):
        first.merge(second)
    assert first.num_frames == 4  # nothing merged
    assert_results_equal(first.compute(), before)
    with pytest.raises(ValueError, match=r'4 frame\(s\) are held by both'):
        first.merge(first)
    # Disjoint frames of one sequence still merge (a sequence split over ranks).
    assert first.merge(accumulate(frames[4:], **SMALL_CFG)).num_frames == len(frames)


def test_merge_names_at_most_a_few_shared_frames():
    from lags.evaluation.functional.stq import MAX_NAMED_FRAMES

    frames = random_frames(np.random.default_rng(12), num_sequences=2, num_frames=4)
    acc = accumulate(frames, **SMALL_CFG)
    with pytest.raises(ValueError, match=r'8 frame\(s\).* \.\.\.$') as info:
        acc.merge(accumulate(frames, **SMALL_CFG))
    assert str(info.value).count('(ours: frame') == MAX_NAMED_FRAMES


def test_state_dict_keeps_the_frames_and_rejects_a_state_that_lists_one_twice():
    frames = random_frames(np.random.default_rng(13), num_sequences=1, num_frames=2)
    acc = accumulate(frames, **SMALL_CFG)
    state = pickle.loads(pickle.dumps(acc.state_dict()))
    restored = STQAccumulator.from_state_dict(state)
    assert restored.frames == acc.frames == (('scene-0', 0, 'scene-0-00'), ('scene-0', 1, 'scene-0-01'))
    with pytest.raises(ValueError, match=r'cannot merge: 2 frame\(s\) are held by both'):
        restored.merge(STQAccumulator.from_state_dict(state))
    doubled = dict(state, frames=state['frames'] * 2, num_frames=4)
    with pytest.raises(ValueError, match=r"frame 0 of sequence 'scene-0' .* already added"):
        STQAccumulator.from_state_dict(doubled)
    with pytest.raises(ValueError, match='num_frames=3 but lists 2 frames'):
        STQAccumulator.from_state_dict(dict(state, num_frames=3))
    with pytest.raises(KeyError, match='frames'):
        STQAccumulator.from_state_dict({k: v for k, v in state.items() if k != 'frames'})
