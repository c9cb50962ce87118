"""``get_state`` / ``set_state`` of the runtime tracker and of every association baseline: a round
trip restores exactly, a restored tracker continues as one that never diverged, a state is a copy,
and nothing but ``state_attrs`` changes while tracking."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from mmdet3d.registry import MODELS

from lags.models.trackers import LaGSRuntimeTracker, LaGSTrackFrame
from lags.structures import GridSpec, LaGSTrackInstances
from tests.structures._tracks import OCC_RANGE, detections, pose, redetect

from .associators._scenes import CAR, box_mask
from .associators._scenes import GRID as ASSOC_GRID
from .associators._scenes import frame as assoc_frame
from .associators._scenes import pose as assoc_pose

ASSOCIATORS = (
    'LaGSPerFrameAssociator',
    'LaGSMinVISAssociator',
    'LaGSCTVISAssociator',
    'LaGSLCAAssociator',
    'LaGSAB3DMOTAssociator',
)


def assert_same(a, b, where: str = 'state') -> None:
    """Deep equality of states: dicts, sequences, arrays, tensors, dataclasses, plain objects."""
    assert type(a) is type(b), f'{where}: {type(a).__name__} != {type(b).__name__}'
    if isinstance(a, dict):
        assert list(a) == list(b), f'{where}: keys {list(a)} != {list(b)}'
        for key in a:
            assert_same(a[key], b[key], f'{where}[{key!r}]')
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), f'{where}: length {len(a)} != {len(b)}'
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f'{where}[{i}]')
    elif isinstance(a, torch.Tensor):
        assert a.dtype == b.dtype and torch.equal(a, b), where
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype, where
        np.testing.assert_array_equal(a, b, err_msg=where)
    elif dataclasses.is_dataclass(a):
        assert_same(a.fields(), b.fields(), where)
    elif hasattr(a, '__dict__'):
        assert_same(vars(a), vars(b), where)
    else:
        assert a == b, f'{where}: {a!r} != {b!r}'


# ---------------------------------------------------------------------- runtime tracker
def _tracker() -> LaGSRuntimeTracker:
    return MODELS.build(dict(type='LaGSRuntimeTracker', grid=GridSpec(OCC_RANGE, (0.4, 0.4, 0.4))))


def _step(tracker: LaGSRuntimeTracker, t: int, start: bool = False, shift: float = 0.0):
    """One frame: the ego moves +1 m per frame, two fresh detections, the tracks re-detected 0.5 m
    further along x with score 0.9; ``shift`` moves everything (a diverging frame)."""
    tracks = tracker.propagate(pose(0.0, (float(t), 0.0, 0.0)), 0.5 * t, sequence_start=start)
    dets = detections([[2.0 * t + shift, 1.0, 0.5], [-5.0 + shift, 3.0, 0.5]], [0.9, 0.3], seed=t)
    slots = tracker.slots(dets, tracks)
    head = dets
    if tracks is not None:
        moved = tracks.boxes[:, :3] + torch.tensor([0.5 + shift, 0.0, 0.0], dtype=torch.float64)
        head = LaGSTrackInstances.cat([dets, redetect(tracks, moved, [0.9] * len(tracks))])
    refined = head.replace(future_valid=torch.ones_like(head.future_valid))
    out = tracker.update(LaGSTrackFrame(slots, head, refined))
    return out.instances.ids.tolist(), out.instances.boxes.clone()


def test_runtime_tracker_round_trip_and_continuation():
    never, restored = _tracker(), _tracker()
    for t in range(3):
        assert _step(never, t, start=t == 0)[0] == _step(restored, t, start=t == 0)[0]
    snapshot = restored.get_state()
    assert list(snapshot) == list(LaGSRuntimeTracker.state_attrs) and snapshot['tracks'] is not None
    restored.set_state(restored.get_state())  # a round trip changes nothing
    assert_same(restored.get_state(), snapshot)
    kept = restored.get_state()
    for t in (3, 4):  # diverge: other detections, a new sequence
        _step(restored, t, start=t == 4, shift=3.0)
    assert_same(snapshot, kept)  # the frames after get_state() left it as it was
    restored.propagate(pose(0.0, (9.0, 0.0, 0.0)), 9.0)  # a frame that fails before update()
    restored.set_state(snapshot)
    for t in (3, 4, 5):
        ids_a, boxes_a = _step(never, t)
        ids_b, boxes_b = _step(restored, t)
        assert ids_a == ids_b and torch.equal(boxes_a, boxes_b)
    assert_same(restored.get_state(), never.get_state())
    # set_state copied the snapshot in: the frames after it did not change it
    assert_same(snapshot, kept)


def test_set_state_refuses_a_state_with_other_keys():
    tracker = _tracker()
    state = tracker.get_state()
    state.pop('next_id')
    with pytest.raises(ValueError, match=r"missing \['next_id'\], unknown \['extra'\]"):
        tracker.set_state(dict(state, extra=1))
    with pytest.raises(TypeError, match='needs a dict from get_state'):
        tracker.set_state([1, 2])


def _config_attrs(obj) -> dict:
    return {k: v for k, v in vars(obj).items() if k not in type(obj).state_attrs}


def test_only_the_state_changes_while_the_runtime_tracker_tracks():
    tracker = _tracker()
    before = _config_attrs(tracker)
    for t in range(3):
        _step(tracker, t, start=t == 0)
    after = _config_attrs(tracker)
    assert list(after) == list(before) and all(after[k] is before[k] for k in before)


# ---------------------------------------------------------------------- associators
def _associator(name: str):
    return MODELS.build(dict(type=name, grid=ASSOC_GRID))


def _sequence(num_frames: int = 8) -> list:
    """Two cars driving towards each other, the ego moving +0.5 m per frame; the instance order
    flips every other frame. Embeddings per car (MinVIS / CTVIS), with a little noise."""
    out = []
    for t in range(num_frames):
        masks = [box_mask(1 + t, 4 + t, 5, 7), box_mask(12 - t, 15 - t, 7, 9)]
        rng = np.random.default_rng(t)
        embeds = np.eye(8)[:2] + 0.01 * rng.standard_normal((2, 8))
        order = [0, 1] if t % 2 == 0 else [1, 0]
        out.append(
            assoc_frame(
                [masks[i] for i in order],
                [CAR, CAR],
                assoc_pose(0.5 * t),
                start=t == 0,
                embeddings=embeds[order],
            )
        )
    return out


@pytest.mark.parametrize('name', ASSOCIATORS)
def test_associator_round_trip_and_continuation(name):
    frames = _sequence(8)
    never, restored = _associator(name), _associator(name)
    before = _config_attrs(restored)
    for frame in frames[:4]:
        never.associate(frame)
        restored.associate(frame)
    snapshot = restored.get_state()
    restored.set_state(restored.get_state())
    assert_same(restored.get_state(), snapshot)
    kept = restored.get_state()
    for frame in (frames[7], frames[0]):  # diverge: a far frame, then a new sequence
        restored.associate(frame)
    restored.set_state(snapshot)
    for frame in frames[4:]:
        np.testing.assert_array_equal(restored.associate(frame), never.associate(frame))
    assert_same(restored.get_state(), never.get_state())
    assert_same(snapshot, kept)  # neither the diverging frames nor the later ones touched it
    after = _config_attrs(restored)
    assert list(after) == list(before) and all(after[k] is before[k] for k in before)
