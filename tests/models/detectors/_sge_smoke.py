"""SGE detectors for the tests: the smoke configs of ``configs/lags/`` with the real ``SGEEncoder``
(identity-free release parts: feature-aware EMC, hybrid pruning, opacity confidence) at a small fine
budget, and hand-made frames of a driving ego (``_smoke.frame_results``)."""

from __future__ import annotations

import torch
from mmdet3d.registry import MODELS
from mmengine.registry import init_default_scope

from ._smoke import frame_results, pack, smoke_model_cfg

#: Fine budget of the test encoder (release 8192), fresh samples at least (release 2048).
BUDGET, MIN_FRESH = 128, 32
EGO_SPEED, FRAME_DT = 1.0, 0.5  # m/s along x, seconds between frames


def sge_encoder_cfg(cfg: dict, budget: int = BUDGET, min_fresh: int = MIN_FRESH, **overrides) -> dict:
    """The smoke model's encoder as an ``SGEEncoder`` (release structure, test sizes)."""
    enc = dict(cfg['encoder'])
    streams = {k: dict(v) for k, v in enc['streams'].items()}
    streams['fine']['num_points'] = budget
    enc.update(
        type='SGEEncoder',
        streams=streams,
        num_layers=1,
        decode_layer=-1,
        memory_stream='fine',
        decode_streams=('fine',),
        keypoint_feats='query',
        keypoint_coords='sampled',
        min_fresh=min_fresh,
        ego_motion=dict(type='LaGSFeatureAwareEMC', motion_hidden_dims=16, init_scale=0.1),
        pruning=dict(
            type='LaGSGaussianPruning',
            keep_range=[-17.0, -17.0, -2.0, 17.0, 17.0, 6.4],
            min_confidence=0.01,
            min_opacity=0.01,
            max_kept=budget - min_fresh,
        ),
        confidence=dict(type='LaGSOpacityConfidence', movable_classes=(2, 3, 4, 5, 6, 7, 9, 10)),
    )
    enc.update(overrides)
    return enc


def build_sge(stage: int = 1, seed: int = 0, warmup_frames: int = 2, **overrides):
    """``SGE`` (stage 1, f1p7-like) or ``SGETracking`` (stage 2, f3p5-like) on the smoke config."""
    init_default_scope('mmdet3d')
    cfg = smoke_model_cfg(stage)
    cfg.update(
        type='SGE' if stage == 1 else 'SGETracking',
        encoder=sge_encoder_cfg(cfg),
        warmup_frames=warmup_frames,
    )
    cfg['decoder'] = dict(cfg['decoder'], num_layers=1, num_instance_queries=10)
    # SGE trains on clips at both stages (warm-up + supervised frames)
    cfg['data_preprocessor'] = dict(cfg['data_preprocessor'], type='LaGSClipDataPreprocessor')
    cfg.update(overrides)
    torch.manual_seed(seed)
    model = MODELS.build(cfg)
    model.init_weights()
    return model


def frame(model, t: int, start: bool = False, timestamp: float | None = None, token: str | None = None):
    """(images, data sample) of frame ``t`` of a drive along x (``FRAME_DT`` s apart)."""
    time = FRAME_DT * t if timestamp is None else timestamp
    results = frame_results(model, t, ego_x=EGO_SPEED * FRAME_DT * t, timestamp=time, start=start)
    if token is not None:
        results['token'] = token
    return pack(results)


def predict(model, item, seed: int = 0, **kwargs):
    """``model.predict`` on one frame with the global RNG seeded (the sampler's draws)."""
    data = model.data_preprocessor(dict(inputs=dict(img=[item[0]]), data_samples=[item[1].clone()]), False)
    torch.manual_seed(seed)
    with torch.no_grad():
        return model.predict(data['inputs'], data['data_samples'], **kwargs)[0]
