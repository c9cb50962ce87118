"""Parity of the Gaussian decoding heads and the query projections with the released model
(fixture ``gaussian_decoders``: ``gaussian_pyramid_projs``, ``cls/reg/emb_decoder_gauss`` and the
decoding of the 11 regression outputs, for both streams)."""

from __future__ import annotations

import pytest
import torch

from lags.models.encoders import GaussianDecodingHead, GaussianQueryProjection
from lags.release.common import ReleasedKeyError
from lags.release.gaussian_heads import convert_gaussian_head, convert_query_projection
from lags.structures import GridSpec
from tests.parity.official import (
    EXPERIMENTS,
    Fixture,
    block_param_count,
    load_manifest,
    official_state,
)

STAGE = 'gaussian_decoders'
STREAMS = ('coarse', 'fine')
#: Released sizes (README "Configuration per block").
VOXEL_SIZE = (0.4, 0.4, 0.4)
EMBED_DIMS = 256
NUM_HIDDEN_LAYERS = 2
NUM_SEM_CLASSES = {'nus': 17, 'waymo': 15}
PYRAMID_CHANNELS = {'coarse': 96, 'fine': 32}
SCALE_RANGE = {'coarse': (1.0, 3.0), 'fine': (0.1, 1.5)}
VOXEL_RANGE = (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4)
#: (rtol, atol_scale) per dtype (FIXTURES.md: MLP stages 1e-9 in float64; 1e-5 in float32).
TOLERANCES = {torch.float64: (1e-9, 1e-10), torch.float32: (1e-5, 1e-5)}
#: Our output key of each fixture name.
DECODED = {
    'logits': 'semantic_logits',
    'centers': 'means',
    'scales': 'scales',
    'rotations': 'rotations',
    'opacities': 'opacities',
}


def _head(stream: str, num_classes: int, **kwargs) -> GaussianDecodingHead:
    return GaussianDecodingHead(
        grid=GridSpec(VOXEL_RANGE, VOXEL_SIZE),
        embed_dims=EMBED_DIMS,
        feat_channels=EMBED_DIMS,
        num_sem_classes=num_classes,
        scale_range=SCALE_RANGE[stream],
        num_hidden_layers=NUM_HIDDEN_LAYERS,
        coord_frame='unit',
        **kwargs,
    )


def _official_head_state(stream: str, seed: str, manifest=None) -> dict[str, torch.Tensor]:
    parts = [
        official_state([f'{kind}_decoder_gauss.{stream}.'], seed=seed, manifest=manifest)
        for kind in ('cls', 'reg', 'emb')
    ]
    return convert_gaussian_head(*parts)


def _official_projection_state(stream: str, seed: str, manifest=None) -> dict[str, torch.Tensor]:
    return convert_query_projection(
        official_state([f'gaussian_pyramid_projs.{stream}.'], seed=seed, manifest=manifest)
    )


@pytest.fixture(scope='module')
def fixture() -> Fixture:
    return Fixture(STAGE)


def test_fixture_config_is_the_released_one(fixture):
    cfg = fixture.sidecar['config']
    assert tuple(cfg['voxel_range']) == VOXEL_RANGE
    assert {s: tuple(v) for s, v in cfg['gaussian_scale_range'].items()} == SCALE_RANGE
    assert cfg['pyramid_proj_in'] == PYRAMID_CHANNELS
    assert cfg['num_gaussian_classes'] == NUM_SEM_CLASSES['nus']
    assert cfg['num_gaussian_decoder_layers'] == NUM_HIDDEN_LAYERS
    assert cfg['gaussian_center_decode'] is True
    assert cfg['supervise_intermediate_gaussians'] is False


@pytest.mark.parametrize('dtype', [torch.float64, torch.float32], ids=['fp64', 'fp32'])
@pytest.mark.parametrize('stream', STREAMS)
def test_query_projection_parity(fixture, stream, dtype):
    rtol, atol_scale = TOLERANCES[dtype]
    proj = GaussianQueryProjection(PYRAMID_CHANNELS[stream], EMBED_DIMS)
    proj.load_state_dict(_official_projection_state(stream, fixture.seed), strict=True)
    proj = proj.to(dtype).eval()
    with torch.no_grad():
        out = proj(fixture.input(f'{stream}:raw_voxel_feats', dtype))
    fixture.check(f'{stream}:proj', out, rtol=rtol, atol_scale=atol_scale)


@pytest.mark.parametrize('dtype', [torch.float64, torch.float32], ids=['fp64', 'fp32'])
@pytest.mark.parametrize('stream', STREAMS)
def test_gaussian_head_parity(fixture, stream, dtype):
    rtol, atol_scale = TOLERANCES[dtype]
    # The fixture's float64 run builds the voxel range in float64 (see
    # test_float32_range_differs_from_the_fixture_by_its_rounding_only); in float32 both agree.
    head = _head(stream, NUM_SEM_CLASSES['nus'], range_in_float32=False)
    head.load_state_dict(_official_head_state(stream, fixture.seed), strict=True)
    head = head.to(dtype).eval()
    query = fixture.input(f'{stream}:query', dtype)  # (1, L, n, C)
    coords = fixture.input(f'{stream}:query_coords', dtype)  # (1, L, n, 3) in [0, 1], (x, y, z)
    num_layers = query.shape[1]
    with torch.no_grad():
        # Every layer decoded on its own (``all_layers:*``), raw regression included.
        per_layer = [head(query[:, i], coords[:, i]) for i in range(num_layers)]
        raw = torch.stack([head.geometry_decoder(query[:, i]) for i in range(num_layers)], 1)
        # The released rule: geometry and logits from the penultimate layer, the splatted feature from
        # the last one.
        official = head(query[:, -2], coords[:, -2], feature_query=query[:, -1])
        official_raw = head.geometry_decoder(query[:, -2])
    for name, ours in DECODED.items():
        stacked = torch.stack([out[ours] for out in per_layer], 1)
        fixture.check(f'{stream}:all_layers:{name}', stacked, rtol=rtol, atol_scale=atol_scale)
        fixture.check(f'{stream}:official:{name}', official[ours][:, None], rtol=rtol, atol_scale=atol_scale)
    fixture.check(f'{stream}:all_layers:raw_reg', raw, rtol=rtol, atol_scale=atol_scale)
    fixture.check(f'{stream}:official:raw_reg', official_raw[:, None], rtol=rtol, atol_scale=atol_scale)
    fixture.check(f'{stream}:emb_last_layer', official['features'], rtol=rtol, atol_scale=atol_scale)
    # The feature is the last layer's alone: it ignores the query it would otherwise come from.
    torch.testing.assert_close(official['features'], head(query[:, -1], coords[:, -1])['features'])


@pytest.mark.parametrize('stream', STREAMS)
def test_float32_range_differs_from_the_fixture_by_its_rounding_only(fixture, stream):
    """The released ``decode_gaussian_queries`` builds ``torch.as_tensor(voxel_range)`` (float32) and an
    official float64 run would promote that float32 range; the fixture keeps it in float64
    (FIXTURES.md, "Official dtypes"). Our default (``range_in_float32=True``) follows the released code,
    so in float64 its centres differ from the fixture's by exactly the range's float32 rounding: x and y
    (+-40 m, exact in float32) match, z_min = -1 is exact and z_max = 5.4 is not."""
    query = fixture.input(f'{stream}:query')[:, -2]
    coords = fixture.input(f'{stream}:query_coords')[:, -2]
    means = {}
    for in_float32 in (True, False):
        head = _head(stream, NUM_SEM_CLASSES['nus'], range_in_float32=in_float32)
        head.load_state_dict(_official_head_state(stream, fixture.seed), strict=True)
        with torch.no_grad():
            means[in_float32] = head.double().eval()(query, coords)['means']
    hi = torch.tensor(VOXEL_RANGE[3:], dtype=torch.float64)
    rounding = (hi.float().double() - hi).abs()  # (0, 0, ~9.5e-8) m
    assert rounding[:2].eq(0).all() and rounding[2] > 0
    diff = (means[True] - means[False]).abs().amax(dim=(0, 1))
    assert diff[:2].eq(0).all()
    assert 0 < diff[2] <= rounding[2] * (1 + 1e-6)
    fixture.check(f'{stream}:official:centers', means[False][:, None], rtol=1e-9, atol_scale=1e-10)


def test_every_fixture_output_is_compared(fixture):
    """Guards the parity tests above against a fixture output they do not name."""
    names = {f'{s}:proj' for s in STREAMS} | {f'{s}:emb_last_layer' for s in STREAMS}
    for s in STREAMS:
        for group in ('all_layers', 'official'):
            names |= {f'{s}:{group}:{n}' for n in (*DECODED, 'raw_reg')}
    assert set(fixture.outputs()) == names


@pytest.mark.parametrize('experiment', sorted(EXPERIMENTS))
def test_param_counts_and_strict_load_match_the_released_checkpoints(experiment):
    manifest = load_manifest(experiment)
    num_classes = NUM_SEM_CLASSES[EXPERIMENTS[experiment][1]]
    totals = {'cls': 0, 'reg': 0, 'emb': 0, 'proj': 0}
    for stream in STREAMS:
        head = _head(stream, num_classes)
        head.load_state_dict(_official_head_state(stream, 'A', manifest), strict=True)
        proj = GaussianQueryProjection(PYRAMID_CHANNELS[stream], EMBED_DIMS)
        proj.load_state_dict(_official_projection_state(stream, 'A', manifest), strict=True)
        for kind, module in (
            ('cls', head.semantic_decoder),
            ('reg', head.geometry_decoder),
            ('emb', head.feature_decoder),
        ):
            count = sum(p.numel() for p in module.parameters())
            assert count == block_param_count(manifest, f'{kind}_decoder_gauss.{stream}.'), (kind, stream)
            totals[kind] += count
        assert sum(p.numel() for p in head.parameters()) == sum(
            block_param_count(manifest, f'{kind}_decoder_gauss.{stream}.') for kind in ('cls', 'reg', 'emb')
        )
        totals['proj'] += sum(p.numel() for p in proj.parameters())
    for kind in ('cls', 'reg', 'emb'):
        assert totals[kind] == block_param_count(manifest, f'{kind}_decoder_gauss.')
    assert totals['proj'] == block_param_count(manifest, 'gaussian_pyramid_projs.')


def test_released_block_totals():
    """README totals: cls 273,954 (Waymo 272,926), reg 268,822, emb 396,800, projections 164,864."""
    expected = {
        'nus': {'semantic_decoder': 273_954, 'geometry_decoder': 268_822, 'feature_decoder': 396_800},
        'waymo': {'semantic_decoder': 272_926, 'geometry_decoder': 268_822, 'feature_decoder': 396_800},
    }
    for dataset, counts in expected.items():
        heads = [_head(s, NUM_SEM_CLASSES[dataset]) for s in STREAMS]
        for attr, total in counts.items():
            ours = sum(p.numel() for head in heads for p in getattr(head, attr).parameters())
            assert ours == total, (dataset, attr)
    projs = [GaussianQueryProjection(PYRAMID_CHANNELS[s], EMBED_DIMS) for s in STREAMS]
    assert sum(p.numel() for proj in projs for p in proj.parameters()) == 164_864


def test_converters_reject_unknown_keys():
    state = {'0.weight': torch.zeros(2, 2), '1.weight': torch.zeros(2)}
    with pytest.raises(ReleasedKeyError, match='gaussian_pyramid_projs'):
        convert_query_projection(state)
    with pytest.raises(ReleasedKeyError, match='reg_decoder_gauss'):
        convert_gaussian_head({'0.bias': torch.zeros(2)}, {'0.running_mean': torch.zeros(2)}, {})
    with pytest.raises(ReleasedKeyError, match='emb_decoder_gauss'):
        convert_gaussian_head({'0.bias': torch.zeros(2)}, {'0.bias': torch.zeros(2)}, {})
