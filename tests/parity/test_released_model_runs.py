"""The released architecture end to end: the paper stage-2 configs (V99 and R50), with a small grid,
fewer Gaussians / queries / layers and small images, train on a clip (every released block gets a
gradient) and run sequential tracking inference through the released ST-Refiner and joint merge.

Same modules and wiring as the paper configs; only sizes shrink, so that a broken connection between
the released blocks fails here on CPU in seconds.
"""

from __future__ import annotations

import os.path as osp

import pytest
import torch
from mmdet3d.registry import MODELS
from mmengine.config import Config
from mmengine.dataset import pseudo_collate
from mmengine.registry import init_default_scope

import lags  # noqa: F401  (registration)
from tests.conftest import REPO_ROOT
from tests.models.detectors._smoke import frame_results, pack

SMALL = {
    'model.grid.range': [-16.0, -16.0, -1.0, 16.0, 16.0, 5.4],
    'model.grid.voxel_size': [0.8, 0.8, 0.8],
    'model.encoder.num_layers': 2,
    'model.encoder.streams.fine.num_points': 128,
    'model.encoder.streams.coarse.num_points': 16,
    'model.decoder.num_layers': 2,
    'model.decoder.num_instance_queries': 12,
    'model.decoder.num_semantic_queries': 8,
}
CONFIGS = {
    'v99': 'lags-2s_v99_8xb1-12e_occ3d-nus-panoptic-stage2.py',
    'r50': 'lags-2s_r50_8xb1-12e_occ3d-nus-panoptic-stage2.py',
}
EGO_SPEED, FRAME_DT = 1.0, 0.5


def build(backbone: str):
    cfg = Config.fromfile(osp.join(REPO_ROOT, 'configs', 'lags', CONFIGS[backbone]))
    cfg.merge_from_dict(SMALL)
    init_default_scope('mmdet3d')
    torch.manual_seed(0)
    model = MODELS.build(cfg.model)
    model.init_weights()
    return model


def _frame(model, t: int, start: bool):
    results = frame_results(model, t, ego_x=EGO_SPEED * FRAME_DT * t, timestamp=FRAME_DT * t, start=start)
    return pack(results, frame=model.grid.frame)


@pytest.fixture(scope='module', params=sorted(CONFIGS))
def model(request):
    return build(request.param)


def test_the_small_model_has_the_released_blocks(model):
    assert type(model.view_transformer.depth_head).__name__ == 'CameraAwareDepthNet'
    assert type(model.encoder.transformer).__name__ == 'LaGSHierarchicalGaussianTransformer'
    assert type(model.encoder.merge).__name__ == 'LaGSVoxelAggregateFuse'
    assert type(model.decoder.head).__name__ == 'LaGSDualStreamTrackingHead'
    assert model.refiner.enabled and sorted({k.split('.')[0] for k in model.refiner.state_dict()}) == [
        'reasoner'
    ]
    assert model.panoptic_fusion_head.merge_mode == 'joint'


def test_clip_training_reaches_every_released_block(model):
    model.train()
    model.zero_grad()
    frames = [_frame(model, t, t == 0) for t in range(2)]
    item = dict(inputs=dict(img=torch.stack([f[0] for f in frames])), data_samples=[f[1] for f in frames])
    data = model.data_preprocessor(pseudo_collate([item]), training=True)
    losses = model(data['inputs'], data['data_samples'], mode='loss')
    for key in ('loss_depth', 'loss_gaussian_sem', 'loss_voxel', 'loss_inst_mask', 'loss_sem_mask'):
        assert any(k.endswith(key) or k == key for k in losses), (key, sorted(losses))
    total = sum(v for k, v in losses.items() if 'loss' in k)
    assert torch.isfinite(total)
    total.backward()
    for name in ('view_transformer', 'voxel_backbone', 'encoder', 'decoder', 'refiner'):
        grads = [p.grad for p in getattr(model, name).parameters() if p.grad is not None]
        assert grads and any(float(g.abs().sum()) > 0 for g in grads), name


def test_sequential_tracking_inference_runs_the_released_refiner(model):
    model.eval()
    tracker, fusion = model.tracker, model.panoptic_fusion_head
    names = ('birth_score_thr', 'output_score_thr', 'track_score_thr', 'record_score_thr')
    saved = [getattr(tracker, n) for n in names], fusion.score_thr
    # Random weights give arbitrary scores: every slot is recorded, born and reported, so that the
    # bookkeeping (not chance) decides what the second frame sees.
    for n in names:
        setattr(tracker, n, -1.0)
    fusion.score_thr = -1.0
    try:
        carried, seen = set(), set()
        with torch.no_grad():
            for t in range(2):
                img, sample = _frame(model, t, t == 0)
                data = model.data_preprocessor(
                    dict(inputs=dict(img=[img]), data_samples=[sample]), training=False
                )
                out = model(data['inputs'], data['data_samples'], mode='predict')[0]
                assert out.pred_pano_sem.shape == tuple(model.grid.shape)
                if t == 0:
                    assert set(out.pred_pano_inst.unique().tolist()) - {0}, 'frame 0 paints no instance'
                    carried = set(tracker.tracks.ids.tolist())
                else:
                    seen = set(tracker.tracks.ids.tolist())
        # the tracks of frame 0 were carried into frame 1's slots (and kept, all being active)
        assert carried and carried <= seen, (carried, seen)
    finally:
        for n, v in zip(names, saved[0]):
            setattr(tracker, n, v)
        fusion.score_thr = saved[1]
