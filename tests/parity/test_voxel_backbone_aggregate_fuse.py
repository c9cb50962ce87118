"""Parity of the voxel CNNs with the released model: ``voxel_backbone`` (ResNet3d) as ``VoxelFPN`` and
``voxel_aggregate`` + ``voxel_fuse`` + ``voxel_predictor`` as ``LaGSVoxelAggregateFuse``.

The fixture's volumes are (B, C, Z, Y, X); ours are (B, C, X, Y, Z), so inputs and outputs are permuted
here and the converter reverses the kernels' spatial axes.
"""

from __future__ import annotations

import pytest
import torch
from mmdet3d.registry import MODELS

from lags.release.common import ReleasedKeyError
from lags.release.voxel_cnn import convert_voxel_backbone, convert_voxel_merge
from tests.parity.official import (
    EXPERIMENTS,
    Fixture,
    block_param_count,
    load_manifest,
    official_state,
)

STAGE = 'voxel_backbone_aggregate_fuse'
MERGE_PREFIXES = ('voxel_aggregate.', 'voxel_fuse.', 'voxel_predictor.')
#: (dtype, rtol, atol_scale): FIXTURES.md's suggestion for CNN stages.
PRECISIONS = [(torch.float64, 1e-9, 1e-10), (torch.float32, 1e-5, 1e-5)]


def _num_classes(manifest: dict) -> int:
    (entry,) = [e for e in manifest['entries'] if e['name'] == 'voxel_predictor.2.bias']
    return int(entry['shape'][0])


def _backbone_cfg(fixture_cfg: dict | None = None) -> dict:
    cfg = dict(type='VoxelFPN', shortcut_kernel=3, always_shortcut=True)
    if fixture_cfg is not None:
        cfg.update(
            in_channels=fixture_cfg['in_channels'],
            num_blocks=tuple(fixture_cfg['num_blocks']),
            channels=tuple(fixture_cfg['num_channels']),
            strides=tuple(fixture_cfg['strides']),
        )
    return cfg


def _merge_cfg(num_classes: int, fixture_cfg: dict | None = None) -> dict:
    cfg = dict(type='LaGSVoxelAggregateFuse', num_classes=num_classes)
    if fixture_cfg is not None:
        cfg.update(
            pyramid_channels=tuple(fixture_cfg['in_channels']), out_channels=fixture_cfg['out_channels']
        )
    return cfg


def _merge_state(seed: str, manifest: dict | None = None) -> dict[str, torch.Tensor]:
    parts = [official_state([p], seed=seed, manifest=manifest) for p in MERGE_PREFIXES]
    return convert_voxel_merge(*parts)


def _zyx_to_xyz(volume: torch.Tensor) -> torch.Tensor:
    """(B, C, Z, Y, X) <-> (B, C, X, Y, Z) (its own inverse)."""
    return volume.permute(0, 1, 4, 3, 2)


@pytest.fixture(scope='module')
def fixture() -> Fixture:
    return Fixture(STAGE)


@pytest.fixture(scope='module')
def models(fixture):
    cfg = fixture.sidecar['config']
    num_classes = int(fixture.sidecar['shapes']['predictor'][1])
    backbone = MODELS.build(_backbone_cfg(cfg['voxel_backbone']))
    merge = MODELS.build(_merge_cfg(num_classes, cfg['voxel_aggregate']))
    backbone.load_state_dict(
        convert_voxel_backbone(official_state(['voxel_backbone.'], seed=fixture.seed)), strict=True
    )
    merge.load_state_dict(_merge_state(fixture.seed), strict=True)
    return backbone.eval(), merge.eval()


@pytest.mark.parametrize('dtype,rtol,atol_scale', PRECISIONS, ids=['float64', 'float32'])
def test_voxel_cnns_match_fixture(fixture, models, dtype, rtol, atol_scale):
    backbone, merge = (m.to(dtype) for m in models)
    volume = _zyx_to_xyz(fixture.input('voxel_feats', dtype))
    gaussian_occ = _zyx_to_xyz(fixture.input('gaussian_occ', dtype))
    with torch.no_grad():
        pyramid = backbone(volume)
        aggregate = merge.aggregate(pyramid)
        fused = merge(gaussian_occ, pyramid)
        predictor = merge.predict_semantics(fused)
    outputs = {f'pyramid{i}': level for i, level in enumerate(pyramid)}
    outputs.update(aggregate=aggregate, fused=fused, predictor=predictor)
    assert sorted(outputs) == fixture.outputs()
    for name, ours in outputs.items():
        fixture.check(name, _zyx_to_xyz(ours), rtol=rtol, atol_scale=atol_scale)


def test_fixture_fails_on_wrong_concat_order(fixture, models):
    """The check can fail: cat([main, aggregate]) (the reversed order) is far off the fixture."""
    backbone, merge = (m.to(torch.float64) for m in models)
    volume = _zyx_to_xyz(fixture.input('voxel_feats'))
    gaussian_occ = _zyx_to_xyz(fixture.input('gaussian_occ'))
    with torch.no_grad():
        pyramid = backbone(volume)
        wrong = merge.fuse(torch.cat([gaussian_occ, merge.aggregate(pyramid)], 1))
    with pytest.raises(AssertionError):
        fixture.check('fused', _zyx_to_xyz(wrong), rtol=1e-5, atol_scale=1e-5)


@pytest.mark.parametrize('experiment', sorted(EXPERIMENTS))
def test_released_sizes_convert_strictly_and_count(experiment):
    """Every released checkpoint's voxel CNNs convert and load strictly into the default-sized modules,
    with the manifest's parameter counts."""
    manifest = load_manifest(experiment)
    num_classes = _num_classes(manifest)
    backbone = MODELS.build(_backbone_cfg())
    merge = MODELS.build(_merge_cfg(num_classes))
    n_backbone = sum(p.numel() for p in backbone.parameters())
    n_merge = sum(p.numel() for p in merge.parameters())
    assert n_backbone == block_param_count(manifest, 'voxel_backbone.') == 2_988_544
    assert n_merge == sum(block_param_count(manifest, p) for p in MERGE_PREFIXES)
    backbone.load_state_dict(
        convert_voxel_backbone(official_state(['voxel_backbone.'], seed='B', manifest=manifest)), strict=True
    )
    merge.load_state_dict(_merge_state('B', manifest), strict=True)
    assert merge.num_classes == num_classes


def test_converter_reverses_kernel_axes():
    """An official [C_out, C_in, kz, ky, kx] kernel lands as [C_out, C_in, kx, ky, kz] (and the
    ConvTranspose3d [C_in, C_out, kz, ky, kx] ones likewise)."""
    manifest = load_manifest()
    state = official_state(['voxel_backbone.'], seed='A', manifest=manifest)
    ours = convert_voxel_backbone(state)
    official = state['layers.0.0.conv1.weight']
    assert torch.equal(ours['stages.0.0.conv1.conv.weight'][:, :, 2, 1, 0], official[:, :, 0, 1, 2])
    agg = official_state(['voxel_aggregate.'], seed='A', manifest=manifest)
    merged = convert_voxel_merge(
        agg,
        official_state(['voxel_fuse.'], seed='A', manifest=manifest),
        official_state(['voxel_predictor.'], seed='A', manifest=manifest),
    )
    up = agg['blocks.0.conv1.weight']
    assert torch.equal(merged['up_blocks.1.0.conv.weight'][:, :, 0, 1, 2], up[:, :, 2, 1, 0])


def test_converter_names_unknown_keys():
    manifest = load_manifest()
    state = official_state(['voxel_backbone.'], seed='A', manifest=manifest)
    state['layers.0.0.extra.weight'] = torch.zeros(1)
    with pytest.raises(ReleasedKeyError, match='layers.0.0.extra.weight'):
        convert_voxel_backbone(state)
    fuse = official_state(['voxel_fuse.'], seed='A', manifest=manifest)
    fuse['2.weight'] = torch.zeros(1)
    with pytest.raises(ReleasedKeyError, match='voxel_fuse'):
        convert_voxel_merge(
            official_state(['voxel_aggregate.'], seed='A', manifest=manifest),
            fuse,
            official_state(['voxel_predictor.'], seed='A', manifest=manifest),
        )
