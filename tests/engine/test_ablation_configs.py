"""Every ablation of the paper (configs/ablations/) is a short delta that loads and builds, and its
delta reaches the model it describes."""

from __future__ import annotations

import glob
import os.path as osp

import pytest
import torch
from mmdet3d.registry import MODELS
from mmengine.config import Config
from mmengine.registry import init_default_scope

import lags  # noqa: F401  (registration)

REPO_ROOT = osp.dirname(osp.dirname(osp.dirname(osp.abspath(__file__))))
ABLATIONS = osp.join(REPO_ROOT, 'configs', 'ablations')
MAIN_STAGE2 = osp.join(REPO_ROOT, 'configs', 'lags', 'lags-2s_v99_8xb1-12e_occ3d-nus-panoptic-stage2.py')
#: A delta config is short: a comment, its base and a few lines of overrides.
MAX_DELTA_LINES = 15

#: name -> (encoder type, fine-stream points or None, has a coarse stream, encoder layers, decoder
#: layers, refiner enabled), the rows of the paper's encoder and decoder ablation tables.
EXPECTED = {
    'cotr-1l': ('COTREncoder', None, False, 1, 4, True),
    'cotr-2l': ('COTREncoder', None, False, 2, 4, True),
    'cotr-4l': ('COTREncoder', None, False, 4, 4, True),
    'cotr-1l-dec1l': ('COTREncoder', None, False, 1, 1, True),
    'cotr-1l-norefine': ('COTREncoder', None, False, 1, 4, False),
    'lags-1s-8192-1l': ('LatentGaussianEncoder', 8192, False, 1, 4, True),
    'lags-1s-8192-2l': ('LatentGaussianEncoder', 8192, False, 2, 4, True),
    'lags-1s-8192-4l': ('LatentGaussianEncoder', 8192, False, 4, 4, True),
    'lags-1s-2048-4l': ('LatentGaussianEncoder', 2048, False, 4, 4, True),
    'lags-1s-4096-4l': ('LatentGaussianEncoder', 4096, False, 4, 4, True),
    'lags-2s-512-2048-4l': ('LatentGaussianEncoder', 2048, True, 4, 4, True),
    'lags-2s-512-4096-4l': ('LatentGaussianEncoder', 4096, True, 4, 4, True),
}


def _stage2(name: str) -> str:
    return osp.join(ABLATIONS, f'{name}_stage2.py')


def test_every_ablation_file_is_listed_and_short():
    files = sorted(glob.glob(osp.join(ABLATIONS, '*.py')))
    names = {osp.basename(f).rsplit('_stage', 1)[0] for f in files}
    assert names == set(EXPECTED), names ^ set(EXPECTED)
    for path in files:
        with open(path) as f:
            lines = [line for line in f if line.strip()]
        assert len(lines) <= MAX_DELTA_LINES, f'{path} has {len(lines)} lines: a delta config should be short'


@pytest.mark.parametrize('name', sorted(EXPECTED))
def test_the_stage2_config_describes_the_ablation(name):
    enc_type, fine_points, coarse, enc_layers, dec_layers, refine = EXPECTED[name]
    model = Config.fromfile(_stage2(name)).model
    assert model.encoder.type == enc_type
    assert model.encoder.num_layers == enc_layers and model.decoder.num_layers == dec_layers
    if enc_type == 'LatentGaussianEncoder':
        assert model.encoder.streams.fine.num_points == fine_points
        assert ('coarse' in model.encoder.streams) == coarse
        if coarse:
            assert model.encoder.streams.coarse.num_points == 512
    assert model.decoder.get('with_gaussian_attn', True) == coarse  # the decoder's default is True
    # Stage 2: clips, tracker, refiner (on or off) and its losses, from the stage-1 checkpoint.
    assert model.data_preprocessor.type == 'LaGSClipDataPreprocessor'
    assert model.tracker.type == 'LaGSRuntimeTracker' and model.refiner.enabled == refine
    assert model.refiner_loss.type == 'PFTrackRefinerLoss'
    cfg = Config.fromfile(_stage2(name))
    assert cfg.train_dataloader.dataset.num_frames == 3 and 'stage1' in cfg.load_from
    # only the refiner and the learned query features of the released stage 2 start fresh
    assert tuple(cfg.load_from_partial.allow_missing) == ('refiner.', 'decoder.head.inst_content.')
    assert cfg.model.grid.frame == 'ego'  # Occ3D-nuScenes


@pytest.mark.parametrize(
    'name', sorted(n for n in EXPECTED if osp.exists(osp.join(ABLATIONS, f'{n}_stage1.py')))
)
def test_the_stage1_model_builds(name):
    init_default_scope('mmdet3d')
    model_cfg = Config.fromfile(osp.join(ABLATIONS, f'{name}_stage1.py')).model.to_dict()
    with torch.device('meta'):  # the architecture without allocating 100 M parameters
        model = MODELS.build(model_cfg)
    enc_type, fine_points, coarse, enc_layers, dec_layers, _ = EXPECTED[name]
    assert type(model.encoder).__name__ == enc_type
    transformer = getattr(model.encoder, 'transformer', None)  # LaGS: the released transformer; COTR: none
    layers = model.encoder.layers if transformer is None else transformer.layers
    assert len(layers) == enc_layers and model.decoder.num_layers == dec_layers
    if fine_points is not None:
        assert model.encoder.samplers[0].num_points == fine_points
        assert model.encoder.provides_coarse_gaussians == coarse
    assert model.decoder.with_gaussian_attn == coarse


def test_the_main_config_is_not_repeated_as_an_ablation():
    main = Config.fromfile(MAIN_STAGE2).model
    assert main.encoder.streams.fine.num_points == 8192 and main.encoder.streams.coarse.num_points == 512
    assert main.encoder.num_layers == 4 and main.decoder.num_layers == 4 and main.refiner.enabled
