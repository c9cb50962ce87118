"""Released image blocks: ``img_backbone.`` (VoVNet-99-eSE / mmdet ResNet-50) and ``img_neck.`` (the
authors' FPN) convert and load strictly for every manifest, with the manifests' parameter counts.

No forward fixture covers these blocks (FIXTURES.md "Not covered"); the neck's function is checked
against the official FPN's documented forward written out with plain ``F.conv2d`` on the *official*
tensors, which ties every converted key to the level it must act on.
"""

from __future__ import annotations

import functools

import pytest
import torch
import torch.nn.functional as F
from mmdet3d.registry import MODELS

import lags  # noqa: F401  (registration)
from lags.release import ReleasedKeyError
from lags.release.image import convert_img_backbone, convert_img_neck
from tests.parity import official
from tests.parity.official import EXPERIMENTS, block_param_count, official_state

#: The paper configs' image blocks per backbone (released values).
BACKBONES = {
    'v99': dict(type='VoVNetV2', depth=99, out_indices=(2, 3), norm_eval=True),
    'r50': dict(
        type='mmdet.ResNet',
        depth=50,
        num_stages=4,
        out_indices=(0, 1, 2, 3),
        frozen_stages=1,
        norm_cfg=dict(type='BN', requires_grad=True),
        norm_eval=True,
        style='pytorch',
    ),
}
NECKS = {
    'v99': dict(type='LaGSFPN', in_channels=[768, 1024], out_channels=256, num_outs=1),
    'r50': dict(type='LaGSFPN', in_channels=[256, 512, 1024, 2048], out_channels=256, num_outs=4),
}
PARAMS = {
    'img_backbone.': {'v99': 69_523_520, 'r50': 23_508_032},
    'img_neck.': {'v99': 1_049_344, 'r50': 3_344_384},
}
SEED = 'A'


@functools.cache
def _manifest(name: str) -> dict:
    return official.load_manifest(name)


def load_manifest(name: str) -> dict:
    return _manifest(name)


def _count(model: torch.nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


@pytest.fixture(scope='module')
def built():
    return {
        (kind, backbone): MODELS.build(cfg)
        for kind, table in (('img_backbone.', BACKBONES), ('img_neck.', NECKS))
        for backbone, cfg in table.items()
    }


def _entries(manifest: dict, prefix: str) -> list[tuple[str, tuple[int, ...]]]:
    return [(e['name'], tuple(e['shape'])) for e in manifest['entries'] if e['name'].startswith(prefix)]


@pytest.mark.parametrize('prefix', ['img_backbone.', 'img_neck.'])
def test_param_counts_and_keys_of_all_manifests(built, prefix):
    """Every manifest's block has our parameter count and the keys / shapes of its backbone's
    f3 nuScenes manifest (so the strict load below covers all eight)."""
    for experiment, (backbone, _, _) in EXPERIMENTS.items():
        manifest = load_manifest(experiment)
        assert _count(built[(prefix, backbone)]) == block_param_count(manifest, prefix), experiment
        assert block_param_count(manifest, prefix) == PARAMS[prefix][backbone], experiment
        reference = load_manifest(f'lags_2s-{backbone}-nusc-f3')
        assert _entries(manifest, prefix) == _entries(reference, prefix), experiment


@pytest.mark.parametrize('backbone', ['v99', 'r50'])
@pytest.mark.parametrize('prefix', ['img_backbone.', 'img_neck.'])
def test_strict_load(built, backbone, prefix):
    manifest = load_manifest(f'lags_2s-{backbone}-nusc-f3')
    model = built[(prefix, backbone)]
    state = official_state([prefix], seed=SEED, manifest=manifest)
    if prefix == 'img_backbone.':
        converted = convert_img_backbone(state, backbone=backbone)
    else:
        converted = convert_img_neck(state)
    model.load_state_dict(converted, strict=True)
    ours = model.state_dict()
    # Every tensor arrives unchanged (rename-only mappings) and no two keys collide.
    assert len(converted) == len(state) == len(ours)
    for key, value in converted.items():
        assert torch.equal(ours[key], value), key


def test_r50_mapping_is_identity():
    state = official_state(['img_backbone.'], seed=SEED, manifest=load_manifest('lags_2s-r50-nusc-f1'))
    converted = convert_img_backbone(state, backbone='r50')
    assert list(converted) == list(state)


def test_v99_mapping_names():
    state = official_state(['img_backbone.'], seed=SEED, manifest=load_manifest('lags_2s-v99-nusc-f1'))
    converted = convert_img_backbone(state, backbone='v99')
    pairs = dict(zip(state, converted))
    assert pairs['stem.0.conv.weight'] == 'stem.stem_1/conv.weight'
    assert pairs['stages.2.blocks.8.layers.4.norm.running_var'] == (
        'stage4.OSA4_9.layers.4.OSA4_9_4/norm.running_var'
    )
    assert (
        pairs['stages.3.blocks.0.conv_concat.conv.weight'] == 'stage5.OSA5_1.concat.OSA5_1_concat/conv.weight'
    )
    assert pairs['stages.0.blocks.0.se_block.fc.bias'] == 'stage2.OSA2_1.ese.fc.bias'


def test_unknown_keys_are_rejected():
    with pytest.raises(ReleasedKeyError, match='fc.weight'):
        convert_img_backbone({'fc.weight': torch.zeros(1)}, backbone='r50')
    with pytest.raises(ReleasedKeyError, match='conv_reduce'):
        convert_img_backbone({'stages.0.blocks.0.conv_reduce.conv.weight': torch.zeros(1)}, backbone='v99')
    with pytest.raises(ReleasedKeyError, match='top_layer'):
        convert_img_neck({'top_layer.weight': torch.zeros(1)})
    with pytest.raises(ValueError, match='unknown'):
        convert_img_backbone({}, backbone='r101')


def _official_fpn(state: dict[str, torch.Tensor], inputs: list[torch.Tensor], num_outs: int) -> list:
    """The official FPN forward (out_levels = 0..num_outs-1) on the official tensors."""
    laterals = [
        F.conv2d(x, state[f'lateral_layers.{i}.weight'], state[f'lateral_layers.{i}.bias'])
        for i, x in enumerate(inputs)
    ]
    for i in range(len(laterals) - 1, 0, -1):
        laterals[i - 1] = laterals[i - 1] + F.interpolate(
            laterals[i], size=laterals[i - 1].shape[-2:], mode='nearest'
        )
    return [
        F.conv2d(laterals[j], state[f'out_layers.{j}.weight'], state[f'out_layers.{j}.bias'], padding=1)
        for j in range(num_outs)
    ]


@pytest.mark.parametrize('backbone', ['v99', 'r50'])
def test_neck_forward_follows_official_fpn(built, backbone):
    experiment = f'lags_2s-{backbone}-nusc-f3'
    state = {
        k: v.double()
        for k, v in official_state(['img_neck.'], seed=SEED, manifest=load_manifest(experiment)).items()
    }
    neck = built[('img_neck.', backbone)].double().eval()
    neck.load_state_dict(convert_img_neck(state), strict=True)
    cfg = NECKS[backbone]
    gen = torch.Generator().manual_seed(0)
    # Odd sizes (stride-32 map of a 5x7 stride-16 map is 3x4) exercise size-based upsampling.
    finest = (5 * 2 ** (len(cfg['in_channels']) - 1), 7 * 2 ** (len(cfg['in_channels']) - 1))
    inputs = []
    h, w = finest
    for c in cfg['in_channels']:
        inputs.append(torch.randn(1, c, h, w, generator=gen, dtype=torch.float64))
        h, w = -(-h // 2), -(-w // 2)
    with torch.no_grad():
        ours = neck(inputs)
        expected = _official_fpn(state, inputs, cfg['num_outs'])
    assert len(ours) == len(expected) == cfg['num_outs']
    for level, (a, b) in enumerate(zip(ours, expected)):
        assert a.shape == b.shape == (1, 256, *inputs[level].shape[-2:])
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_v99_backbone_forward_shapes(built):
    """The released V99 returns stages 4-5 (768 / 1024 channels at strides 16 / 32)."""
    model = built[('img_backbone.', 'v99')].eval()
    with torch.no_grad():
        out = model(torch.randn(1, 3, 64, 96))
    assert [tuple(o.shape) for o in out] == [(1, 768, 4, 6), (1, 1024, 2, 3)]
