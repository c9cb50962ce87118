"""LaGS with tracking, built from the smoke stage-2 config: clip training (detaching, refiner losses,
a track keeps its GT) and sequential inference (reset by the data, ids from the tracker)."""

from __future__ import annotations

import pytest
import torch
from mmdet3d.registry import MODELS
from mmengine.dataset import pseudo_collate

from lags.models.detectors import LaGS, LaGSTracking
from lags.structures import NO_GT

from ._smoke import CAR_ID, build_smoke_model, frame_results, pack, smoke_model_cfg

EGO_SPEED, FRAME_DT = 1.0, 0.5  # m/s along x, seconds between frames


@pytest.fixture(scope='module')
def model():
    return build_smoke_model(stage=2)


def _frame(model, t: int, start: bool):
    results = frame_results(model, t, ego_x=EGO_SPEED * FRAME_DT * t, timestamp=FRAME_DT * t, start=start)
    return pack(results)


def _clip_batch(model, num_frames=2):
    frames = [_frame(model, t, t == 0) for t in range(num_frames)]
    # One dataset item of a clip, collated as the dataloader does.
    item = dict(inputs=dict(img=torch.stack([f[0] for f in frames])), data_samples=[f[1] for f in frames])
    return model.data_preprocessor(pseudo_collate([item]), training=True)


def test_tracking_parts_take_the_models_grid_and_the_decoders_sizes(model):
    assert type(model) is LaGSTracking and isinstance(model, LaGS)
    assert model.tracker.grid is model.grid and model.refiner.grid is model.grid
    assert model.refiner.embed_dims == model.decoder.embed_dims == 64
    assert model.refiner.num_classes == len(model.decoder.thing_classes)
    assert model.refiner_loss.thing_classes == model.decoder.thing_classes


def test_clip_preprocessor_stacks_frames(model):
    data = _clip_batch(model, 3)
    assert data['inputs']['imgs'].shape == (1, 3, 6, 3, 64, 128)  # 112 padded to pad_size_divisor 32
    assert len(data['data_samples']) == 1 and len(data['data_samples'][0]) == 3


def test_clip_losses_include_the_refiner_and_are_finite(model):
    model.train()
    model.zero_grad()
    data = _clip_batch(model, 2)
    losses = model(data['inputs'], data['data_samples'], mode='loss')
    for key in ('loss_refine_cls', 'loss_refine_box', 'loss_traj', 'loss_inst_mask', 'loss_depth'):
        assert key in losses and torch.isfinite(losses[key]), key
    total = sum(v for k, v in losses.items() if 'loss' in k)
    total.backward()
    refiner_grads = [p.grad for p in model.refiner.parameters() if p.grad is not None]
    assert refiner_grads and any(g.abs().sum() > 0 for g in refiner_grads)


def test_clip_loss_and_the_single_frame_loss_run_on_the_same_weights(model):
    """LaGSTracking trains on clips; the single-frame LaGS built from the same config without its
    tracking parts trains on frames with the same weights; each refuses the other's input."""
    model.train()
    clip = _clip_batch(model, 2)
    frame = model.data_preprocessor(
        dict(inputs=dict(img=[_frame(model, 0, True)[0]]), data_samples=[_frame(model, 0, True)[1]]),
        training=True,
    )
    with pytest.raises(ValueError, match=r'LaGSTracking takes clips \(B, T, N, 3, H, W\), got single frames'):
        model(frame['inputs'], frame['data_samples'], mode='loss')
    cfg = {
        k: v for k, v in smoke_model_cfg(stage=2).items() if k not in ('tracker', 'refiner', 'refiner_loss')
    }
    single = MODELS.build(dict(cfg, type='LaGS'))
    assert type(single) is LaGS
    fit = single.load_state_dict(model.state_dict(), strict=False)
    assert (
        not fit.missing_keys
        and fit.unexpected_keys
        and all(k.startswith('refiner.') for k in fit.unexpected_keys)
    )
    single.train()
    losses = single(frame['inputs'], frame['data_samples'], mode='loss')
    assert torch.isfinite(losses['loss_inst_mask']) and 'loss_refine_cls' not in losses
    with pytest.raises(ValueError, match='LaGS takes single frames'):
        single(clip['inputs'], clip['data_samples'], mode='loss')
    clip_losses = model(clip['inputs'], clip['data_samples'], mode='loss')
    assert torch.isfinite(clip_losses['loss_inst_mask']) and torch.isfinite(clip_losses['loss_refine_cls'])


def test_second_frame_loss_reaches_the_refiner_but_not_the_first_frames_decoder(model):
    model.train()
    model.zero_grad()
    data = _clip_batch(model, 2)
    frames = list(model.iter_clip(data['inputs']['imgs'][0], data['data_samples'][0]))
    first_out, _ = frames[0]
    second_out, second_losses = frames[1]
    # The matched car of frame 0 became a track of frame 1.
    assert second_out.decoder['num_track_queries'] >= 1
    first_queries = first_out.decoder['inst_queries']
    loss = sum(v for k, v in second_losses.items() if k.startswith('loss_inst') or k.startswith('d0.'))
    refiner_params = list(model.refiner.parameters())
    grads = torch.autograd.grad(loss, [first_queries, *refiner_params], allow_unused=True)
    assert grads[0] is None, 'the first frame decoder received gradient from the second frame'
    assert any(g is not None and g.abs().sum() > 0 for g in grads[1:]), 'no gradient reached the refiner'


def test_a_track_keeps_its_gt_over_the_clip_and_the_refiner_targets_follow_it(model):
    model.train()
    data = _clip_batch(model, 3)
    clip = data['data_samples'][0]
    frames = list(model.iter_clip(data['inputs']['imgs'][0], clip))
    for t, (out, _) in enumerate(frames):
        frame, n_tracks = out.frame, out.decoder['num_track_queries']
        if t > 0:
            # the car is carried by a track, not re-matched among the new detection queries
            assert (frame.gt_ids[:n_tracks] == CAR_ID).sum() == 1
            assert (frame.gt_ids[n_tracks:] == CAR_ID).sum() == 0
        labels, gt_boxes, gt_future, valid = model.refiner_loss.targets(out.refined, clip, t)
        car = (out.refined.gt_ids == CAR_ID).nonzero().squeeze(1)
        assert len(car) == 1 and int(labels[car]) == model.decoder.thing_classes.index(4)
        others = out.refined.gt_ids == NO_GT
        assert (labels[others] == len(model.decoder.thing_classes)).all()
        # The car keeps its place in the grid while the ego drives +x: seen from frame t it moves
        # +x by the ego's step every frame.
        steps = int(valid[car].sum())
        assert steps == len(clip) - 1 - t
        if steps:
            expected = torch.tensor([EGO_SPEED * FRAME_DT, 0.0]).expand(steps, 2)
            torch.testing.assert_close(gt_future[car[0], :steps], expected, atol=1e-5, rtol=0)


def _predict_sequence(model, starts):
    model.eval()
    ids = []
    with torch.no_grad():
        for t, start in enumerate(starts):
            img, sample = _frame(model, t, start)
            data = model.data_preprocessor(
                dict(inputs=dict(img=[img]), data_samples=[sample]), training=False
            )
            out = model(data['inputs'], data['data_samples'], mode='predict')[0]
            ids.append(set(out.pred_pano_inst.unique().tolist()) - {0})
    return ids


def test_sequential_inference_resets_at_sequence_start_and_ids_come_from_the_tracker(model):
    # Force every query to be born so that ids exist without training: lower the thresholds.
    tracker, fusion = model.tracker, model.panoptic_fusion_head
    saved = tracker.birth_score_thr, tracker.output_score_thr, tracker.track_score_thr
    tracker.birth_score_thr = tracker.output_score_thr = tracker.track_score_thr = -1.0
    saved_thr = fusion.score_thr
    fusion.score_thr = 0.0
    try:
        _predict_sequence(model, [True, False])
        assert tracker.next_id > 1
        _predict_sequence(model, [True])
        born_in_first_frame = tracker.next_id - 1
        ids = _predict_sequence(model, [True])
        assert tracker.next_id - 1 == born_in_first_frame  # the new sequence restarted the ids
        assert ids[0] and all(0 < i <= born_in_first_frame for i in ids[0])
    finally:
        tracker.birth_score_thr, tracker.output_score_thr, tracker.track_score_thr = saved
        fusion.score_thr = saved_thr


def test_tracking_inference_rejects_batches(model):
    model.eval()
    items = [_frame(model, 0, True), _frame(model, 1, False)]
    data = model.data_preprocessor(
        dict(inputs=dict(img=[i for i, _ in items]), data_samples=[s for _, s in items]), training=False
    )
    with pytest.raises(ValueError, match='one frame at a time'):
        model(data['inputs'], data['data_samples'], mode='predict')


def test_predict_writes_the_reported_tracks_and_on_request_the_gaussians(model):
    """``pred_track_instances`` are the tracker's reported tracks (every painted id among them, with
    a dataset class, score and box each); ``pred_gaussians`` only when asked for."""
    tracker, fusion = model.tracker, model.panoptic_fusion_head
    saved = tracker.birth_score_thr, tracker.output_score_thr, tracker.track_score_thr
    tracker.birth_score_thr = tracker.output_score_thr = tracker.track_score_thr = -1.0
    saved_thr = fusion.score_thr
    fusion.score_thr = 0.0
    model.eval()
    try:
        for t, start in enumerate([True, False]):
            img, sample = _frame(model, t, start)
            data = model.data_preprocessor(
                dict(inputs=dict(img=[img]), data_samples=[sample]), training=False
            )
            with torch.no_grad():
                (out,) = model(data['inputs'], data['data_samples'], mode='predict', return_gaussians=t == 1)
            tracks = out.pred_track_instances
            k = len(tracks)
            painted = set(out.pred_pano_inst.unique().tolist()) - {0}
            assert k > 0 and painted and painted <= set(tracks.ids.tolist())
            assert len(set(tracks.ids.tolist())) == k and tracks.ids.dtype == torch.long
            assert set(tracks.labels.tolist()) <= set(model.decoder.thing_classes)
            assert tracks.scores.shape == (k,) and tracks.boxes.shape == (k, 9)
            assert ('pred_gaussians' in out) == (t == 1)
        gauss = out.pred_gaussians
        assert len(gauss) == sum(gauss.stream_sizes) and gauss.means.shape == (len(gauss), 3)
        assert out.pred_occupancy.shape == out.pred_pano_sem.shape
    finally:
        tracker.birth_score_thr, tracker.output_score_thr, tracker.track_score_thr = saved
        fusion.score_thr = saved_thr
