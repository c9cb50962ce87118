"""merge_panoptic on hand-made cases (paper's inference merge, stage 18)."""

from __future__ import annotations

import pytest
import torch

from lags.models.decoders import merge_panoptic

THINGS, STUFF, FREE = (4, 7), (11, 16), 17


def _merge(inst_cls, inst_masks, sem_cls, sem_masks, **kw):
    return merge_panoptic(
        torch.tensor(inst_cls),
        torch.tensor(inst_masks),
        torch.tensor(sem_cls),
        torch.tensor(sem_masks),
        THINGS,
        STUFF,
        FREE,
        **kw,
    )


def test_instances_override_stuff_and_free_where_nothing_fires():
    # 5 voxels in a row. Stuff: road on 0-3. Instance 0 (car) on 2-3, voxel 4: nothing.
    sem, inst = _merge(
        inst_cls=[[0.9, 0.1]],
        inst_masks=[[0.1, 0.2, 0.9, 0.8, 0.3]],
        sem_cls=[[0.8, 0.1]],
        sem_masks=[[0.9, 0.9, 0.9, 0.7, 0.1]],
    )
    assert sem.tolist() == [11, 11, 4, 4, FREE]
    assert inst.tolist() == [0, 0, 1, 1, 0]


def test_dominant_query_uses_score_times_mask():
    # Voxel 0: q0 0.9 * 0.6 = 0.54 > q1 0.5 * 0.95 = 0.475 -> q0, although q1's mask is higher;
    # voxel 1: q0 0.9 * 0.52 = 0.468 < q1 0.5 * 0.99 = 0.495 -> q1.
    sem, inst = _merge(
        inst_cls=[[0.9, 0.0], [0.0, 0.5]],
        inst_masks=[[0.6, 0.52], [0.95, 0.99]],
        sem_cls=[[0.0, 0.0]],
        sem_masks=[[0.0, 0.0]],
    )
    assert sem.tolist() == [4, 7]
    assert inst.tolist() == [1, 2]


def test_threshold_drops_low_score_queries():
    # q0 scores 0.15 < 0.2 and is dropped: voxel 1, which only q0 covers, stays free. With the threshold
    # at 0.1, q0 wins voxel 1 (0.15 * 0.99 > 0.3 * 0.2) but not voxel 0 (0.15 * 0.99 < 0.3 * 0.9).
    inst_cls = [[0.15, 0.0], [0.3, 0.0]]
    inst_masks = [[0.99, 0.99], [0.9, 0.2]]
    sem, inst = _merge(inst_cls, inst_masks, [[0.1, 0.0]], [[0.9, 0.9]])
    assert inst.tolist() == [2, 0]
    assert sem.tolist() == [4, FREE]  # the stuff query (score 0.1) is dropped too
    sem_low, inst_low = _merge(inst_cls, inst_masks, [[0.1, 0.0]], [[0.9, 0.9]], score_thr=0.1)
    assert inst_low.tolist() == [2, 1]
    assert sem_low.tolist() == [4, 4]


def test_dominant_mask_below_threshold_leaves_stuff_or_free():
    # Voxel 0: dominant instance mask 0.45 <= 0.5 -> stuff stays; voxel 1: stuff dominant mask 0.4 -> free.
    sem, inst = _merge([[0.9, 0.0]], [[0.45, 0.45]], [[0.0, 0.9]], [[0.8, 0.4]])
    assert sem.tolist() == [16, FREE]
    assert inst.tolist() == [0, 0]
    sem2, _ = _merge(
        [[0.9, 0.0]], [[0.45, 0.45]], [[0.0, 0.9]], [[0.8, 0.4]], stuff_mask_thr=0.3, mask_thr=0.4
    )
    assert sem2.tolist() == [4, 4]


def test_given_track_ids_and_3d_shape():
    inst_masks = torch.zeros(2, 2, 2, 1)
    inst_masks[0, 0] = 0.9
    inst_masks[1, 1] = 0.9
    sem, inst = merge_panoptic(
        torch.tensor([[0.8, 0.0], [0.0, 0.7]]),
        inst_masks,
        torch.zeros(1, 2),
        torch.zeros(1, 2, 2, 1),
        THINGS,
        STUFF,
        FREE,
        inst_ids=torch.tensor([42, 7]),
    )
    assert sem.shape == (2, 2, 1)
    assert inst[0].flatten().tolist() == [42, 42]
    assert inst[1].flatten().tolist() == [7, 7]
    assert sem[1].flatten().tolist() == [7, 7]


def test_no_queries_gives_all_free():
    sem, inst = merge_panoptic(
        torch.zeros(0, 2), torch.zeros(0, 3), torch.zeros(0, 2), torch.zeros(0, 3), THINGS, STUFF, FREE
    )
    assert sem.tolist() == [FREE] * 3 and inst.tolist() == [0] * 3


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match='thing_classes'):
        merge_panoptic(
            torch.zeros(1, 3), torch.zeros(1, 2), torch.zeros(1, 2), torch.zeros(1, 2), THINGS, STUFF, FREE
        )
    # a kept query's id must be above the no-instance id (ours 0)
    with pytest.raises(ValueError, match='inst_ids of kept queries must be above the no-instance id 0'):
        merge_panoptic(
            torch.tensor([[0.9, 0.0]]),
            torch.zeros(1, 2),
            torch.zeros(1, 2),
            torch.zeros(1, 2),
            THINGS,
            STUFF,
            FREE,
            inst_ids=torch.tensor([0]),
        )
    with pytest.raises(ValueError, match=r'inst_ids must be \(1,\) ids'):
        _merge([[0.9, 0.0]], [[0.9]], [[0.0, 0.0]], [[0.0]], inst_ids=torch.tensor([1, 2]))
    with pytest.raises(ValueError, match='inst_valid must be a'):
        _merge([[0.9, 0.0]], [[0.9]], [[0.0, 0.0]], [[0.0]], inst_valid=torch.tensor([1]))
    with pytest.raises(ValueError, match="mode='joint' only"):
        _merge([[0.9, 0.0]], [[0.9]], [[0.0, 0.0]], [[0.0]], return_details=True)


# ------------------------------------------------------------------ the release's rules
def test_score_thresholds_are_strict_and_separate():
    # The release keeps a query iff its score is *above* the threshold: 0.25 at 0.25 is dropped.
    inst_cls, inst_masks = [[0.25, 0.0]], [[0.9, 0.1]]
    sem_cls, sem_masks = [[0.3, 0.0]], [[0.1, 0.9]]
    sem, inst = _merge(inst_cls, inst_masks, sem_cls, sem_masks, score_thr=0.25, mode='joint')
    assert sem.tolist() == [FREE, 11] and inst.tolist() == [0, 0]
    sem, inst = _merge(
        inst_cls, inst_masks, sem_cls, sem_masks, score_thr=0.2, sem_score_thr=0.3, mode='joint'
    )
    assert sem.tolist() == [4, FREE] and inst.tolist() == [1, 0]


def test_invalid_instance_queries_are_dropped():
    # tracking: a query the tracker does not report (instance_valid False) never paints
    sem, inst = _merge(
        [[0.9, 0.0], [0.0, 0.8]],
        [[0.9, 0.1], [0.1, 0.9]],
        [[0.0, 0.0]],
        [[0.0, 0.0]],
        inst_valid=torch.tensor([False, True]),
        mode='joint',
    )
    assert sem.tolist() == [FREE, 7] and inst.tolist() == [0, 2]


def test_joint_dominant_mask_below_threshold_is_free_even_if_another_fires():
    # voxel 0: instance 0.95 x 0.45 = 0.43 dominates stuff 0.5 x 0.8 = 0.4, but its own mask is
    # 0.45 <= 0.5 -> free, although the stuff mask 0.8 fires (the release's masks_to_volume).
    sem, inst = _merge([[0.95, 0.0]], [[0.45]], [[0.5, 0.0]], [[0.8]], mode='joint')
    assert sem.tolist() == [FREE] and inst.tolist() == [0]
    sem, _ = _merge([[0.95, 0.0]], [[0.45]], [[0.5, 0.0]], [[0.8]], mode='override')
    assert sem.tolist() == [11]  # the paper text's override leaves the stuff label


def test_unsorted_thing_classes_map_logit_k_to_class_k():
    # the released nuScenes order: logit 0 car (4), logit 9 barrier (1)
    things = (4, 10, 3, 9, 6, 2, 7, 5, 8, 1)
    probs = torch.eye(10) * 0.9
    masks = torch.eye(10) * 0.9
    sem, inst = merge_panoptic(
        probs, masks, torch.zeros(0, 1), torch.zeros(0, 10), things, (11,), FREE, mode='joint'
    )
    assert sem.tolist() == list(things) and inst.tolist() == list(range(1, 11))


def test_overlap_filter_is_an_option_and_0_drops_only_queries_that_paint_nothing():
    # q1 (score 0.5) is occupied on voxels 1-3 but dominant only on voxel 3 (1/3 of its mask); the
    # semantic query s0 (road, 0.3) wins voxel 0 (0.18 > 0.9 x 0.1).
    inst_cls = [[0.9, 0.0], [0.0, 0.5]]
    inst_masks = [[0.1, 0.9, 0.9, 0.1], [0.1, 0.6, 0.6, 0.9]]
    args = (inst_cls, inst_masks, [[0.3, 0.0]], [[0.6, 0.0, 0.0, 0.0]])
    sem, inst, details = _merge(*args, mode='joint', return_details=True)
    assert inst.tolist() == [0, 1, 1, 2] and sem.tolist() == [11, 4, 4, 7]
    assert details['source_query'].tolist() == [0, 1, 2]  # semantic slot s is Q_i + s
    assert details['dominant_index'].tolist() == [2, 0, 0, 1]
    assert details['n_painted'].tolist() == [2, 1, 1]
    torch.testing.assert_close(details['overlap'], torch.tensor([1.0, 1 / 3, 1.0]))
    assert details['overlap'].dtype == torch.float32  # the release's int / int division
    assert details['included'].tolist() == [True, True, True]
    # Mask2Former-style filter (off in every config): q1 paints 1/3 <= 0.5 of its mask -> dropped,
    # and its voxel stays free (it is not handed to the next query).
    sem, inst = _merge(*args, mode='joint', overlap_thr=0.5)
    assert inst.tolist() == [0, 1, 1, 0] and sem.tolist() == [11, 4, 4, FREE]


def test_release_id_convention_id_zero_is_valid():
    # with no_instance_id=-1 (the release's files) the default ids are the query indices from 0
    sem, inst = _merge(
        [[0.9, 0.0], [0.0, 0.8]], [[0.9, 0.1], [0.1, 0.9]], [[0.0, 0.0]], [[0.0, 0.0]], no_instance_id=-1
    )
    assert inst.tolist() == [0, 1]
    _, inst = _merge(
        [[0.9, 0.0], [0.0, 0.1]], [[0.9, 0.1], [0.1, 0.9]], [[0.0, 0.0]], [[0.0, 0.0]], no_instance_id=-1
    )
    assert inst.tolist() == [0, -1]
