"""SGE detectors (``SGE`` f1p7, ``SGETracking`` f3p5) on the smoke model with the real ``SGEEncoder``:
the memory streamed over 20 frames (bound, resets at a new sequence and at a time gap, a frame
depends on the frames before it and not after a reset), the state protocol, and warm-up training
(no gradient, eval mode, BN statistics untouched, padded duplicates skipped)."""

from __future__ import annotations

import pytest
import torch
from mmdet3d.registry import MODELS
from mmengine.dataset import pseudo_collate
from mmengine.registry import init_default_scope

from lags.models.detectors import SGE, LaGS, LaGSTracking, SGETracking
from lags.models.detectors.sge import first_warmup_frame

from ._sge_smoke import BUDGET, FRAME_DT, build_sge, frame, predict
from ._smoke import smoke_model_cfg

MAX_TIME_GAP = 2.0  # s; frames are FRAME_DT = 0.5 s apart
NEW_SEQUENCE_AT, TIME_GAP_AT, NUM_FRAMES = 12, 16, 20


@pytest.fixture(scope='module')
def model():
    m = build_sge(stage=1, max_time_gap=MAX_TIME_GAP)
    return m.eval()


def _outputs(sample) -> dict[str, torch.Tensor]:
    return dict(
        occupancy=sample.pred_occupancy,
        sem=sample.pred_pano_sem,
        means=torch.as_tensor(sample.pred_gaussians['means']),
    )


def _stream_items(model):
    """20 frames of two sequences: a new sequence at frame 12, a 5 s gap before frame 16."""
    items, time = [], 0.0
    for t in range(NUM_FRAMES):
        time += 5.0 if t == TIME_GAP_AT else FRAME_DT
        items.append(frame(model, t, start=t in (0, NEW_SEQUENCE_AT), timestamp=time))
    return items


def test_types_and_the_streaming_encoder_is_required():
    assert issubclass(SGE, LaGS) and issubclass(SGETracking, LaGSTracking)
    init_default_scope('mmdet3d')
    cfg = smoke_model_cfg(1)
    cfg.update(type='SGE', warmup_frames=7)
    with pytest.raises(ValueError, match='streaming encoder.*SGEEncoder.*LatentGaussianEncoder'):
        MODELS.build(cfg)


def test_first_warmup_frame_skips_the_leading_duplicates_as_released():
    assert first_warmup_frame(list('abcdefgh'), 7) == 0
    assert first_warmup_frame(list('aaaaaabc'), 7) == 5  # runs a, b; then c is supervised
    assert first_warmup_frame(list('aaaaaaab'), 7) == 6  # the last duplicate only
    assert first_warmup_frame(list('aaaaaaaa'), 7) == 6  # the scene's first frame: one copy of it
    assert first_warmup_frame(list('aaaaaaab'), 5) == 4  # f3p5: supervised a, a, b
    assert first_warmup_frame(list('ab'), 0) == 0
    with pytest.raises(ValueError, match='cannot have 8 warm-up frames'):
        first_warmup_frame(list('abcdefgh'), 8)


def test_20_streamed_frames_bound_reset_and_dependence(model):
    items = _stream_items(model)
    model.sequence_state.reset()
    for t, item in enumerate(items):
        streamed = _outputs(predict(model, item, seed=t, return_gaussians=True))
        memory = model.memory_state.memory
        assert len(memory) <= BUDGET == model.memory_budget == model.encoder.budget
        reset = t in (0, NEW_SEQUENCE_AT, TIME_GAP_AT)
        # ages count the frames a Gaussian was carried: all fresh right after a reset
        assert (int(memory.age.max()) == 0) == reset, t
        if t in (5, NEW_SEQUENCE_AT, TIME_GAP_AT, NUM_FRAMES - 1):
            # the same frame with a fresh memory and the same random draws
            kept = model.sequence_state.get_state()
            model.sequence_state.reset()
            fresh = _outputs(predict(model, item, seed=t, return_gaussians=True))
            model.sequence_state.set_state(kept)
            same = all(torch.equal(streamed[k], fresh[k]) for k in streamed)
            assert same == reset, f'frame {t}: streamed {"==" if same else "!="} fresh'
    # the state carried is exactly the last frame's (pose and time of frame 19)
    assert model.memory_state.timestamp == pytest.approx(items[-1][1].metainfo['timestamp'])


def test_state_round_trip_and_time_order(model):
    model.sequence_state.reset()
    predict(model, frame(model, 0, start=True), seed=0)
    saved = model.sequence_state.get_state()
    a = _outputs(predict(model, frame(model, 1), seed=1, return_gaussians=True))
    model.sequence_state.set_state(saved)
    b = _outputs(predict(model, frame(model, 1), seed=1, return_gaussians=True))
    assert all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(ValueError, match='before the memory.*sequence_start=True'):
        predict(model, frame(model, 0, start=False, timestamp=-1.0), seed=0)
    with pytest.raises(ValueError, match="keys \\['memory', 'tracker'\\]"):
        model.sequence_state.set_state({'memory': saved['memory']})


def _clip(model, tokens: list[str]):
    """One collated training clip whose frame t has token ``tokens[t]`` (equal tokens: the same frame)."""
    frames, seen = [], {}
    for tok in tokens:
        t = seen.setdefault(tok, len(seen))
        frames.append(frame(model, t, start=not frames, token=tok))
    item = dict(inputs=dict(img=torch.stack([f[0] for f in frames])), data_samples=[f[1] for f in frames])
    return model.data_preprocessor(pseudo_collate([item]), training=True)


def _record(model):
    """Hooks recording every encoder call (grad mode, model mode, memory given) and every BN call's
    (frame number (1-based, counted by the image backbone), mode, grad mode)."""
    calls, bn_modes, frames = [], [], []

    def on_encoder(module, args, kwargs):
        mem = kwargs.get('memory')
        calls.append(
            dict(
                grad=torch.is_grad_enabled(),
                training=model.training,
                memory=None if mem is None else len(mem),
                memory_grad=None if mem is None else bool(mem.query.requires_grad),
            )
        )

    def on_bn(module, args):
        bn_modes.append((len(frames), module.training, torch.is_grad_enabled()))

    handles = [model.encoder.register_forward_pre_hook(on_encoder, with_kwargs=True)]
    handles.append(model.img_backbone.register_forward_pre_hook(lambda m, a: frames.append(1)))
    handles += [
        m.register_forward_pre_hook(on_bn)
        for m in model.modules()
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)
    ]
    return calls, bn_modes, handles


def _bn_state(model) -> dict[str, torch.Tensor]:
    return {
        k: v.clone() for k, v in model.state_dict().items() if 'running_' in k or 'num_batches_tracked' in k
    }


def test_warmup_builds_the_memory_without_gradient_in_eval_mode():
    model = build_sge(stage=1, warmup_frames=3)  # f1p7 at test length: 3 warm-up + 1 supervised
    model.train()
    modes = {n: m.training for n, m in model.named_modules()}
    data = _clip(model, ['a', 'a', 'b', 'c'])  # a padded clip: the leading 'a' is skipped
    calls, bn_modes, handles = _record(model)
    before = _bn_state(model)
    try:
        losses = model(data['inputs'], data['data_samples'], mode='loss')
    finally:
        for h in handles:
            h.remove()
    # warm-up: frames 1 ('a') and 2 ('b') under no_grad in eval mode, then the supervised frame 3
    assert [(c['grad'], c['training']) for c in calls] == [(False, False), (False, False), (True, True)]
    assert calls[0]['memory'] is None and calls[1]['memory'] > 0 and calls[2]['memory'] > 0
    assert calls[2]['memory_grad'] is False  # the supervised frame starts from a detached memory
    assert {k for k, _, _ in bn_modes} == {1, 2, 3}
    assert all(not training and not grad for k, training, grad in bn_modes if k <= 2)
    assert all(training and grad for k, training, grad in bn_modes if k == 3)
    # BN statistics move only with the supervised frame: one update per train-mode BN call
    after = _bn_state(model)
    tracked = [k for k in after if k.endswith('num_batches_tracked')]
    assert sum(int(after[k] - before[k]) for k in tracked) == sum(1 for k, t, _ in bn_modes if k == 3 and t)
    # the model's modes are restored, the training clip's memory is dropped
    assert {n: m.training for n, m in model.named_modules()} == modes
    assert model.memory_state.memory is None
    total = sum(v for k, v in losses.items() if 'loss' in k)
    assert torch.isfinite(total)
    model.zero_grad()
    total.backward()
    # the supervised frame's memory went through the feature-aware compensation, which now learns
    assert model.encoder.ego_motion.update_gate.grad is not None


def test_warmup_keeps_eval_mode_and_refuses_short_clips():
    model = build_sge(stage=1, warmup_frames=3).eval()
    data = _clip(model, ['a', 'b', 'c', 'd'])
    imgs, clip = data['inputs']['imgs'][0], data['data_samples'][0]
    assert model.warmup(imgs, clip) == 3 and not model.training
    assert int(model.memory_state.memory.age.max()) == 2  # built over frames 0, 1, 2
    short = _clip(model, ['a', 'b', 'c'])
    with pytest.raises(ValueError, match='warmup_frames=3 \\+ at least one supervised frame'):
        model.train()(short['inputs'], short['data_samples'], mode='loss')


def test_tracking_trains_after_warmup_with_fresh_track_queries_and_resets_at_a_gap():
    model = build_sge(stage=2, warmup_frames=2, max_time_gap=MAX_TIME_GAP)  # f3p5 at test length
    model.train()
    data = _clip(model, ['a', 'b', 'c', 'd'])
    tracks_in, grad_in = [], []

    def on_decoder(module, args, kwargs):
        tracks_in.append(kwargs.get('track_queries') is not None)
        grad_in.append(torch.is_grad_enabled())

    handle = model.decoder.register_forward_pre_hook(on_decoder, with_kwargs=True)
    try:
        losses = model(data['inputs'], data['data_samples'], mode='loss')
    finally:
        handle.remove()
    # the warm-up never decodes; the first supervised frame has no track queries yet
    assert grad_in == [True, True] and tracks_in[0] is False
    for key in ('loss_refine_cls', 'loss_inst_mask', 'loss_depth'):
        assert key in losses and torch.isfinite(losses[key]), key
    # inference: a time gap starts a new sequence for the tracker as for the memory
    model.eval()
    model.sequence_state.reset()
    resets = []
    reset = model.tracker.reset
    model.tracker.reset = lambda: (resets.append(1), reset())[1]
    try:
        predict(model, frame(model, 0, start=True, timestamp=0.0))
        predict(model, frame(model, 1, timestamp=FRAME_DT))
        assert len(resets) == 1 and int(model.memory_state.memory.age.max()) == 1
        predict(model, frame(model, 2, timestamp=FRAME_DT + 3 * MAX_TIME_GAP))
    finally:
        del model.tracker.reset
    assert len(resets) == 2 and int(model.memory_state.memory.age.max()) == 0
    state = model.sequence_state.get_state()
    assert set(state) == {'memory', 'tracker'} and state['tracker']['frame_timestamp'] == pytest.approx(
        FRAME_DT + 3 * MAX_TIME_GAP
    )


@pytest.mark.parametrize(
    'warmup, tokens, runs',
    [
        (7, 'aaaaaabc', [5, 6]),  # f1p7 at the release's length: 'b' is the scene's second frame
        (7, 'aaaaaaaa', [6]),  # f1p7 on the scene's first frame: one copy of it
        (5, 'aaaaaabc', [4]),  # f3p5: the supervised frames are 'a', 'b', 'c'
        (5, 'abcdefgh', [0, 1, 2, 3, 4]),
    ],
)
def test_release_length_warmup_runs_only_the_frames_after_the_padding(model, warmup, tokens, runs):
    data = _clip(model, list(tokens))
    seen = []
    handle = model.img_backbone.register_forward_pre_hook(lambda m, a: seen.append(len(seen)))
    kept = model.warmup_frames
    model.warmup_frames = warmup
    try:
        first = model.warmup(data['inputs']['imgs'][0], data['data_samples'][0])
    finally:
        model.warmup_frames = kept
        handle.remove()
    assert first == warmup and len(seen) == len(runs)
    assert int(model.memory_state.memory.age.max()) == len(runs) - 1
    assert model.memory_state.timestamp == pytest.approx(
        data['data_samples'][0][runs[-1]].metainfo['timestamp']
    )
