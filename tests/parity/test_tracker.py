"""Parity of the runtime tracker's bookkeeping (LaGSRuntimeTracker) with the official ``tracker``
fixture: a scripted sequence of detection queries and tracks, replayed frame by frame.

Replay protocol (FIXTURES_TESTPATH_B.md), per frame: build the slots (fresh detection queries, then
the kept tracks), check what the head receives, give the tracker the scripted head outputs
(``head_cache_*``) and refined outputs (``cache_*``) of those slots, and compare the decisions, the
track state, the box output and the survival with the release's.

Conventions: the fixture's reference points are normalised over the release's ``pc_range`` and its
boxes are the released 10-value code; ours are normalised over the grid (here the Occ3D grid, so that
the conversion is exercised) and metric 9-value boxes. Inputs are converted to ours, outputs back to
the release's. Buffer entries that hold no frame (history slots with ``hist_padding_masks`` True,
future steps shifted in empty, the fresh detection query's empty box) are representation-dependent
don't-care values, never read by either implementation: for those only the masks are compared.
"""

from __future__ import annotations

import pytest
import torch

import lags  # noqa: F401  (registration)
from lags.models.task_modules import released_code_to_boxes
from lags.models.trackers import LaGSRuntimeTracker, LaGSTrackFrame
from lags.structures import GridSpec, LaGSTrackInstances
from tests.parity.official import Fixture, _close

STAGE = 'tracker'
#: (rtol, atol_scale) per dtype (FIXTURES_TESTPATH_B.md: geometry rtol 1e-9 in float64, atol
#: 2e-5 x max|ref| in float32; scores exact since they are float32 copies).
TOLERANCES = {torch.float64: (1e-9, 1e-12), torch.float32: (0.0, 2e-5)}
#: Our grid (the Occ3D nuScenes one): not the release's pc_range, so the normalisations differ.
GRID = GridSpec((-40.0, -40.0, -1.0, 40.0, 40.0, 5.4), (0.4, 0.4, 0.4))
#: Ours [x, y, z, l, w, h, yaw, vx, vy] -> the release's box output [x, y, z, w, l, h, yaw, vx, vy].
OUT_BOX_ORDER = [0, 1, 2, 4, 3, 5, 6, 7, 8]


class _Frames:
    """The fixture's per-frame arrays and the conversions between its conventions and ours."""

    def __init__(self, fixture: Fixture, dtype: torch.dtype) -> None:
        self.fx, self.dtype = fixture, dtype
        cfg = fixture.sidecar['config']
        pc = torch.tensor(cfg['pc_range'], dtype=torch.float64)
        self.pc_lo, self.pc_size = pc[:3], pc[3:] - pc[:3]
        self.g_lo = torch.tensor(GRID.range[:3], dtype=torch.float64)
        self.g_size = torch.tensor(GRID.range[3:], dtype=torch.float64) - self.g_lo

    def inp(self, name: str) -> torch.Tensor:
        return self.fx.input(name, torch.float64)

    def ref(self, name: str) -> torch.Tensor:
        return torch.from_numpy(self.fx.npz[f'output:{name}'])

    def ref_boxes(self, name: str) -> torch.Tensor:
        """A stored box output in our box convention. The comparison is in ours: the release's
        (sin, cos) pairs are float32 values, not exactly of unit norm, which a yaw cannot keep."""
        return released_code_to_boxes(self.ref(name).double())

    def pc_to_grid(self, points: torch.Tensor) -> torch.Tensor:
        return ((self.pc_lo + points.double() * self.pc_size - self.g_lo) / self.g_size).to(self.dtype)

    def grid_to_pc(self, points: torch.Tensor) -> torch.Tensor:
        return (self.g_lo + points.double() * self.g_size - self.pc_lo) / self.pc_size

    def boxes(self, code: torch.Tensor) -> torch.Tensor:
        return released_code_to_boxes(code.double()).to(self.dtype)

    def close(
        self, label: str, ours: torch.Tensor, ref: torch.Tensor, mask: torch.Tensor | None = None
    ) -> None:
        rtol, atol_scale = TOLERANCES[self.dtype]
        ours, ref = ours.detach().double(), ref.double()
        assert ours.shape == ref.shape, f'{label}: shape {tuple(ours.shape)} != fixture {tuple(ref.shape)}'
        if mask is not None:
            ours, ref = ours[mask], ref[mask]
        if ref.numel():
            _close(f'{STAGE}:{label}', ours, ref, rtol, atol_scale)

    def exact(self, label: str, ours: torch.Tensor, ref: torch.Tensor) -> None:
        assert ours.shape == ref.shape, f'{label}: shape {tuple(ours.shape)} != fixture {tuple(ref.shape)}'
        assert torch.equal(ours.cpu(), ref), (
            f'{STAGE}:{label}: ours {ours.tolist()} != fixture {ref.tolist()}'
        )


def _tracker(cfg: dict) -> LaGSRuntimeTracker:
    return LaGSRuntimeTracker(
        grid=GRID,
        birth_score_thr=cfg['score_threshold'],
        track_score_thr=cfg['score_threshold'],
        record_score_thr=cfg['record_threshold'],
        output_score_thr=cfg['output_threshold'],
        max_age_since_update=cfg['max_age_since_update'],
        max_reported_boxes=cfg['bbox_max_num'],
        post_center_range=cfg['post_center_range'],
        use_future_motion=cfg['use_motion_prediction_ref_update'],
        first_id=0,  # the release numbers tracks from 0 (ours from 1 in the configs: pano_inst 0 = none)
    )


def _cached(fr: _Frames, slots: LaGSTrackInstances, t: int, prefix: str) -> LaGSTrackInstances:
    """The slots with the scripted head (``head_cache_``) or refined (``cache_``) outputs of frame t."""
    f = f'f{t}.{prefix}'
    out = slots.replace(
        query=fr.inp(f + 'query_feats').to(fr.dtype),
        ref_points=fr.pc_to_grid(fr.inp(f + 'reference_points')),
        boxes=fr.boxes(fr.inp(f + 'bboxes')),
        cls_logits=fr.inp(f + 'logits').to(fr.dtype),
        scores=fr.inp(f + 'scores').to(fr.dtype),
    )
    if prefix == 'cache_':
        out = out.replace(
            future_motion=fr.inp(f + 'motion_predictions').to(fr.dtype),
            future_valid=torch.ones_like(slots.future_valid),
        )
    return out


def _check_head_inputs(fr: _Frames, slots: LaGSTrackInstances, t: int, num_dets: int) -> None:
    f = f'f{t}.'
    num = len(fr.inp(f + 'cache_scores'))
    assert len(slots) == num, f'frame {t}: {len(slots)} slots, the release has {num}'
    fr.exact(f + 'slot_obj_idxes_in', slots.ids, fr.ref(f + 'slot_obj_idxes_in'))
    fr.close(
        f + 'head_reference_points', fr.grid_to_pc(slots.ref_points), fr.ref(f + 'head_reference_points')
    )
    fr.close(f + 'head_query_feats', slots.query, fr.ref(f + 'head_query_feats'))
    # The fresh detection query's box is the empty instance's (zeros in the release code).
    is_track = torch.arange(num) >= num_dets
    fr.close(f + 'head_bboxes', slots.boxes, fr.ref_boxes(f + 'head_bboxes'), is_track)


def _check_state(fr: _Frames, out, t: int) -> None:
    f = f'f{t}.'
    st = out.state
    scores32 = lambda x: x.float()  # noqa: E731  (the release keeps scores in float32)
    fr.exact(
        f + 'scores_after_frame_shift',
        scores32(out.scores_after_shift),
        fr.ref(f + 'scores_after_frame_shift'),
    )
    for name, ours in (
        ('recorded', out.recorded),
        ('active', out.active),
        ('output_mask', out.output_mask),
        ('track_query_mask', out.track_query_mask),
        ('kept', out.kept),
    ):
        fr.exact(f + name, ours, fr.ref(f + name))
    fr.exact(f + 'scores', scores32(st.scores), fr.ref(f + 'scores'))
    fr.exact(f + 'obj_idxes', st.ids, fr.ref(f + 'obj_idxes'))
    fr.exact(f + 'disappear_time', st.misses, fr.ref(f + 'disappear_time'))

    # The state carried on. A fresh detection query that is not recorded holds the empty instance's
    # position (dropped at the end of the frame).
    defined = out.recorded | (st.ids == fr.ref(f + 'slot_obj_idxes_in'))
    fr.close(f + 'logits', st.cls_logits, fr.ref(f + 'logits'))
    fr.close(f + 'query_feats', st.query, fr.ref(f + 'query_feats'))
    fr.close(f + 'reference_points', fr.grid_to_pc(st.ref_points), fr.ref(f + 'reference_points'), defined)
    fr.close(f + 'bboxes', st.boxes, fr.ref_boxes(f + 'bboxes'), defined)
    motion = fr.ref(f + 'motion_predictions')
    fr.close(f + 'motion_predictions', st.future_motion, motion)
    # Steps shifted in empty hold zero motion in the release (its motion is never ego-moved).
    fut_valid = (motion != 0).any(-1)
    fr.exact(f + 'future_valid (from motion_predictions)', st.future_valid, fut_valid)
    fr.close(f + 'fut_xyz', fr.grid_to_pc(st.future_ref_points), fr.ref(f + 'fut_xyz'), fut_valid)
    fr.close(f + 'fut_bboxes', st.future_boxes, fr.ref_boxes(f + 'fut_bboxes'), fut_valid)

    pad = fr.ref(f + 'hist_padding_masks')
    fr.exact(f + 'hist_padding_masks', ~st.hist_valid, pad)
    fr.close(f + 'hist_xyz', fr.grid_to_pc(st.hist_ref_points), fr.ref(f + 'hist_xyz'), ~pad)
    fr.close(f + 'hist_bboxes', st.hist_boxes, fr.ref_boxes(f + 'hist_bboxes'), ~pad)
    fr.exact(f + 'hist_scores', scores32(st.hist_scores), fr.ref(f + 'hist_scores'))
    fr.close(f + 'hist_logits', st.hist_cls_logits, fr.ref(f + 'hist_logits'))
    fr.close(f + 'hist_embeds', st.hist_query, fr.ref(f + 'hist_embeds'))


def _check_boxes(fr: _Frames, out, t: int) -> None:
    f = f'f{t}.'
    box = out.boxes
    fr.exact(f + 'out_slots', box.slots, fr.ref(f + 'out_slots'))
    fr.exact(f + 'out_ids', box.ids, fr.ref(f + 'out_ids'))
    fr.exact(f + 'out_scores', box.scores.float(), fr.ref(f + 'out_scores'))
    fr.exact(f + 'out_labels', box.labels, fr.ref(f + 'out_labels'))
    fr.close(f + 'out_boxes', box.boxes[:, OUT_BOX_ORDER], fr.ref(f + 'out_boxes'))
    fr.close(f + 'out_motion', box.motion, fr.ref(f + 'out_motion'))
    # The reported slots (what the panoptic merge paints) are the output mask, in slot order.
    fr.exact(f + 'reported slots', out.frame_index, out.output_mask.nonzero().squeeze(1))


def _replay(dtype: torch.dtype, on_frame=None) -> None:
    fixture = Fixture(STAGE)
    cfg = fixture.sidecar['config']
    fr = _Frames(fixture, dtype)
    tracker = _tracker(cfg)
    poses, times = fr.inp('ego_to_global'), fr.inp('timestamp')
    det_query = fr.inp('det_query_feats').to(dtype)
    det_ref = fr.pc_to_grid(fr.inp('det_reference_points'))
    num_dets, num_classes = len(det_query), cfg['num_classes']
    assert num_dets == cfg['num_detection_queries']
    for t in range(cfg['frames']):
        tracks = tracker.propagate(poses[t].to(dtype), float(times[t]), sequence_start=t == 0)
        dets = LaGSTrackInstances.from_detections(
            det_query,
            det_ref,
            torch.zeros(num_dets, 9, dtype=dtype),
            torch.zeros(num_dets, num_classes, dtype=dtype),
            num_history=cfg['hist_len'],
            num_future=cfg['fut_len'],
        )
        slots = tracker.slots(dets, tracks)
        _check_head_inputs(fr, slots, t, num_dets)
        frame = LaGSTrackFrame(slots, _cached(fr, slots, t, 'head_cache_'), _cached(fr, slots, t, 'cache_'))
        out = tracker.update(frame)
        _check_state(fr, out, t)
        _check_boxes(fr, out, t)
        if on_frame is not None:
            on_frame(t, out)


@pytest.mark.parametrize('dtype', [torch.float64, torch.float32], ids=['fp64', 'fp32'])
def test_tracker_replays_the_release_bookkeeping(dtype):
    _replay(dtype)


def test_ids_and_lifetimes_match_the_sidecar_summary():
    """The sidecar's readable per-frame summary agrees with the replay (kept ids and miss counts)."""
    fixture = Fixture(STAGE)
    frames = fixture.sidecar['frames']

    def on_frame(t, out):
        summary = frames[t]
        kept = out.kept.nonzero().squeeze(1)
        assert out.state.ids[kept].tolist() == summary['kept_ids'], f'frame {t}'
        assert out.state.misses[kept].tolist() == summary['disappear_time_kept'], f'frame {t}'
        assert [o['slot'] for o in summary['output']] == out.boxes.slots.tolist(), f'frame {t}'

    _replay(torch.float64, on_frame)


@pytest.mark.parametrize(
    'change',
    [
        dict(record_score_thr=0.0),  # every slot recorded (our former "carry the decoded query")
        dict(max_age_since_update=8),  # the former "misses <= 7"
        dict(track_score_thr=0.2),  # alive by the reporting threshold
        dict(first_id=1),  # ids from 1
    ],
    ids=['record-all', 'max-age-8', 'alive-0.2', 'first-id-1'],
)
def test_the_replay_fails_on_other_bookkeeping(change):
    """Each setting the release does not use makes the replay fail (the test is sensitive to it)."""
    original = _tracker

    def patched(cfg):
        tr = original(cfg)
        for key, value in change.items():
            setattr(tr, key, value)
        tr.reset()
        return tr

    globals()['_tracker'] = patched
    try:
        with pytest.raises(AssertionError):
            _replay(torch.float64)
    finally:
        globals()['_tracker'] = original
