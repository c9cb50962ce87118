"""SGE served online: ``LaGSInferencer.step`` carries the Gaussian memory (and the tracker) per
inferencer, equals ``tools/test.py``'s path (``model.test_step`` over the config's test dataset,
frame by frame), and a frame depends on the frames before it within a sequence."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from mmengine.config import Config

from lags.apis import LaGSInferencer
from tests.apis.world import FRAMES_PER_SCENE as N
from tests.apis.world import SMALL_MODEL, SMOKE_S2, VAL_INFOS
from tests.models.detectors._sge_smoke import sge_encoder_cfg

SMOKE_S1 = SMOKE_S2.replace('-8e_synthetic-stage2', '-30e_synthetic-stage1')


def sge_config(stage: int) -> Config:
    """The smoke config (stage 1: ``SGE``, stage 2: ``SGETracking``) with the real ``SGEEncoder``."""
    cfg = Config.fromfile(SMOKE_S1 if stage == 1 else SMOKE_S2)
    cfg.merge_from_dict({k: v for k, v in SMALL_MODEL.items() if not k.startswith('model.encoder')})
    model = cfg.model.to_dict()
    model.update(type='SGE' if stage == 1 else 'SGETracking', warmup_frames=7 if stage == 1 else 5)
    model['encoder'] = sge_encoder_cfg(model)
    model['data_preprocessor'] = dict(model['data_preprocessor'], type='LaGSClipDataPreprocessor')
    cfg.model = model
    return cfg


@pytest.fixture(scope='module', params=[1, 2], ids=['SGE', 'SGETracking'])
def stepper(request, world):
    torch.manual_seed(0)
    return LaGSInferencer(sge_config(request.param), seed=0)


def _offline(stepper, world) -> list:
    from mmdet3d.registry import DATASETS
    from mmengine.dataset import pseudo_collate

    cfg = copy.deepcopy(stepper.cfg.test_dataloader.dataset)
    cfg.update(data_root=world + '/', ann_file=VAL_INFOS)
    dataset = DATASETS.build(cfg)
    model = stepper.model
    model.sequence_state.reset()
    outside = torch.get_rng_state()
    torch.manual_seed(0)
    with torch.no_grad():
        samples = [model.test_step(pseudo_collate([dataset[i]]))[0] for i in range(len(dataset))]
    torch.set_rng_state(outside)
    return samples


def test_online_steps_equal_tools_test_and_carry_the_memory(stepper, world, frames):
    model = stepper.model
    model.sequence_state.reset()
    outside = model.sequence_state.get_state()
    online = [stepper.step(f, return_gaussians=True) for f in frames]
    # the inferencer keeps its own stream: the model's state is left as it was found
    assert model.memory_state.memory is outside['memory']['memory'] is None
    offline = _offline(stepper, world)
    assert len(online) == len(offline) == 2 * N
    for got, sample in zip(online, offline):
        assert got['token'] == sample.metainfo['token']
        np.testing.assert_array_equal(got['pano_sem'], sample.pred_pano_sem.numpy())
        np.testing.assert_array_equal(got['pano_inst'], sample.pred_pano_inst.numpy())
        np.testing.assert_array_equal(got['tracks']['id'], sample.pred_track_instances.ids.numpy())
    # a frame within a sequence depends on the frames before it: the same frame as a new sequence
    # (fresh memory, the same random stream position) gives other Gaussians; a sequence start does not
    for k in (0, 1):
        probe = LaGSInferencer(model, seed=0)
        for f in frames[:k]:
            probe.step(f)
        alone = probe.step(dict(frames[k], new_sequence=True), return_gaussians=True)
        same = np.array_equal(alone['gaussians']['means'], online[k]['gaussians']['means'])
        assert same == online[k]['sequence_start'] == (k == 0), k


def test_two_interleaved_inferencers_equal_one_after_another(stepper, frames):
    model = stepper.model
    solo = LaGSInferencer(model, seed=0)
    expected = [solo.step(f)['pano_sem'] for f in frames]
    a, b = LaGSInferencer(model, seed=0), LaGSInferencer(model, seed=0)
    for f, want in zip(frames, expected):
        np.testing.assert_array_equal(a.step(f)['pano_sem'], want)
        np.testing.assert_array_equal(b.step(f)['pano_sem'], want)
