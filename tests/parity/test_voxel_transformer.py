"""Parity of the encoder's Gaussian transformer with the released model (fixture
``voxel_transformer``: image projections, position encodings, reference points, every op of layer 0,
every layer's output and a 560-token sliding-window case) and its size against every manifest."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from mmdet3d.registry import MODELS

from lags.models.layers import LaGSHierarchicalGaussianTransformer
from lags.release.common import ReleasedKeyError
from lags.release.voxel_transformer import convert_voxel_transformer
from tests.parity.official import EXPERIMENTS, Fixture, block_param_count, load_manifest, official_state

STAGE = 'voxel_transformer'
PREFIX = 'voxel_transformer.'
STREAMS = ('coarse', 'fine')
#: Released configurations per backbone (README "voxel_transformer").
CONFIGS = {
    'v99': dict(type='LaGSHierarchicalGaussianTransformer', img_channels=(256,), cross_attn_level=0),
    'r50': dict(type='LaGSHierarchicalGaussianTransformer', img_channels=(256,) * 4, cross_attn_level=2),
}
#: (rtol, atol_scale) for outputs the fixture stores in float64 (FIXTURES.md: attention stages 1e-8
#: in float64, 1e-5 in float32) ...
TOLERANCES = {torch.float64: (1e-8, 1e-10), torch.float32: (1e-5, 1e-5)}
#: ... and for intermediates it stores in float32 (computed in float64): their storage rounding,
#: 2**-24 relative, bounds what a float64 run can match.
FLOAT32_STORED = (2.0**-23, 1e-10)
#: The perspective position encoding in float32 (FIXTURES.md: atol about 5e-4 x max|ref|).
PERSPECTIVE_FP32 = (1e-5, 5e-4)
#: Fixture op names of layer 0 -> our trace names.
OPS = {
    'op0_coarse_sa': 'coarse_self_attn',
    'op1_coarse_ca_img': 'coarse_img_attn',
    'op2_coarse_ffn': 'coarse_ffn',
    'op3_fine_swsa': 'fine_self_attn',
    'op4_fine_sca': 'fine_img_attn',
    'op5_fine_ffn': 'fine_ffn',
    'op6_smsa_coarse': 'cross_stream_attn.coarse',
    'op6_smsa_fine': 'cross_stream_attn.fine',
    'op7_coarse_ffn': 'coarse_post_ffn',
    'op8_fine_ffn': 'fine_post_ffn',
}


@pytest.fixture(scope='module')
def fixture() -> Fixture:
    return Fixture(STAGE)


@pytest.fixture(scope='module')
def model(fixture: Fixture) -> LaGSHierarchicalGaussianTransformer:
    module = MODELS.build(dict(CONFIGS['v99']))
    state = convert_voxel_transformer(official_state(fixture.prefixes, seed=fixture.seed))
    module.load_state_dict(state, strict=True)
    return module.eval()


def _tol(fixture: Fixture, name: str, dtype: torch.dtype) -> tuple[float, float]:
    if dtype == torch.float32:
        return TOLERANCES[dtype]
    key = f'output:{name}' if f'output:{name}' in fixture.npz else f'output:{name}:subset_val'
    return FLOAT32_STORED if fixture.npz[key].dtype == np.float32 else TOLERANCES[dtype]


def _check(fixture: Fixture, name: str, ours: torch.Tensor, dtype: torch.dtype, tol=None) -> None:
    rtol, atol_scale = tol or _tol(fixture, name, dtype)
    fixture.check(name, ours, rtol=rtol, atol_scale=atol_scale)


def _inputs(fixture: Fixture, dtype: torch.dtype) -> dict:
    img_hw = tuple(int(v) for v in fixture.npz['input:image_shape_hw'])
    return dict(
        img_feats=[fixture.input('image_feats', dtype)],
        coords01={s: fixture.input(f'{s}:query_coords', dtype) for s in STREAMS},
        ego2img=fixture.input('tx_project_ego_to_image', dtype),
        img2ego=fixture.input('tx_unproject_image_to_ego', dtype),
        img_hw=img_hw,
        img_padding=tuple(int(v) for v in fixture.npz['input:image_padding_lrtb']),
    )


@pytest.mark.parametrize('dtype', [torch.float64, torch.float32], ids=['fp64', 'fp32'])
def test_encodings_and_reference_points(fixture, model, dtype) -> None:
    model.to(dtype)
    with torch.no_grad():
        ctx = model.prepare(**_inputs(fixture, dtype))
    _check(fixture, 'image_proj_l0', ctx['img_feats'][0], dtype)
    _check(fixture, 'image_pos_sine', ctx['img_pos_sine'], dtype)
    perspective_tol = PERSPECTIVE_FP32 if dtype == torch.float32 else None
    _check(fixture, 'image_pos_perspective', ctx['img_pos_ray'], dtype, perspective_tol)
    for s in STREAMS:
        _check(fixture, f'{s}:query_pos', ctx['query_pos'][s], dtype)
        _check(fixture, f'{s}:image_ref', ctx['ref_points'][s], dtype)
        expected = torch.from_numpy(fixture.npz[f'output:{s}:image_ref_mask'])
        assert torch.equal(ctx['ref_valid'][s], expected), f'{s}: reference-point validity differs'


@pytest.mark.parametrize('dtype', [torch.float64, torch.float32], ids=['fp64', 'fp32'])
def test_layer0_ops(fixture, model, dtype) -> None:
    model.to(dtype)
    inputs = _inputs(fixture, dtype)
    trace: dict = {}
    with torch.no_grad():
        ctx = model.prepare(**inputs)
        model.layers[0](fixture.input('coarse:query', dtype), fixture.input('fine:query', dtype), ctx, trace)
    for name, ours in OPS.items():
        _check(fixture, f'L0:{name}', trace[ours], dtype)


@pytest.mark.parametrize('dtype', [torch.float64, torch.float32], ids=['fp64', 'fp32'])
def test_all_layers(fixture, model, dtype) -> None:
    model.to(dtype)
    queries = {s: fixture.input(f'{s}:query', dtype) for s in STREAMS}
    with torch.no_grad():
        out = model(queries=queries, **_inputs(fixture, dtype))
    for s in STREAMS:
        assert out[s].shape[1] == len(model.layers)
        for layer in range(len(model.layers)):
            _check(fixture, f'{s}:layer{layer}_out', out[s][:, layer], dtype)


@pytest.mark.parametrize('dtype', [torch.float64, torch.float32], ids=['fp64', 'fp32'])
def test_sliding_window(fixture, model, dtype) -> None:
    """560 tokens > window / 2: the band |i - j| <= 512 is exercised."""
    model.to(dtype)
    query = fixture.input('window:query', dtype)
    with torch.no_grad():
        pos = model.query_pos_embeds['fine'](fixture.input('window:query_coords', dtype))
        out = model.layers[0].fine_self_attn(query, pos)
    _check(fixture, 'window:swsa_out', out, dtype)


@pytest.mark.parametrize('experiment', sorted(EXPERIMENTS))
def test_param_count_and_strict_load(experiment) -> None:
    """Every released checkpoint's block converts, loads strictly and has our module's size."""
    manifest = load_manifest(experiment)
    backbone = EXPERIMENTS[experiment][0]
    module = MODELS.build(dict(CONFIGS[backbone]))
    ours = sum(p.numel() for p in module.parameters())
    assert ours == block_param_count(manifest, PREFIX)
    state = convert_voxel_transformer(official_state([PREFIX], seed='B', manifest=manifest))
    module.load_state_dict(state, strict=True)


def test_unknown_key_is_named() -> None:
    with pytest.raises(ReleasedKeyError, match='transformer.layers.0.operations.9.op.foo'):
        convert_voxel_transformer({'transformer.layers.0.operations.9.op.foo': torch.zeros(1)})


#: The official blocks the released encoder is made of (README "Module tree").
ENCODER_PREFIXES = (
    'gaussian_pyramid_projs.',
    'voxel_transformer.',
    'cls_decoder_gauss.',
    'reg_decoder_gauss.',
    'emb_decoder_gauss.',
    'voxel_aggregate.',
    'voxel_fuse.',
    'voxel_predictor.',
)
RELEASED_GRID = dict(range=(-40.0, -40.0, -1.0, 40.0, 40.0, 5.4), voxel_size=(0.4, 0.4, 0.4))
NUM_CLASSES = {'nus': 18, 'waymo': 16}


def released_encoder_cfg(backbone: str, dataset: str) -> dict:
    """The released encoder (README "Configuration per block") as a LatentGaussianEncoder config."""
    head = dict(num_hidden_layers=2)
    transformer = dict(CONFIGS[backbone])
    return dict(
        type='LatentGaussianEncoder',
        streams=dict(
            fine=dict(
                level=0, in_channels=32, num_points=8192, scale_range=(0.1, 1.5), query_proj=dict(), head=head
            ),
            coarse=dict(
                level=2, in_channels=96, num_points=512, scale_range=(1.0, 3.0), query_proj=dict(), head=head
            ),
        ),
        grid=RELEASED_GRID,
        num_layers=4,
        embed_dims=256,
        num_classes=NUM_CLASSES[dataset],
        free_class=NUM_CLASSES[dataset] - 1,
        img_levels=tuple(range(len(transformer['img_channels']))),
        transformer=transformer,
        decode_layer=-2,
        splat_semantics=False,
        keypoint_feats='features',
        keypoint_coords='sampled',
        serialize_queries=dict(depth=8, order='hilbert'),
        merge=dict(type='LaGSVoxelAggregateFuse', num_classes=NUM_CLASSES[dataset]),
        coarse_stream='coarse',
    )


@pytest.mark.parametrize('experiment', ['lags_2s-v99-nusc-f1', 'lags_2s-r50-nusc-f1', 'lags_2s-v99-waymo-f1'])
def test_whole_encoder_param_count(experiment) -> None:
    """The released encoder config has exactly the official encoder blocks' parameters."""
    manifest = load_manifest(experiment)
    backbone, dataset, _ = EXPERIMENTS[experiment]
    encoder = MODELS.build(released_encoder_cfg(backbone, dataset))
    official = sum(block_param_count(manifest, prefix) for prefix in ENCODER_PREFIXES)
    assert sum(p.numel() for p in encoder.parameters()) == official


@pytest.mark.parametrize('experiment', sorted(EXPERIMENTS))
def test_whole_encoder_converts_and_loads_strictly(experiment) -> None:
    from lags.release.voxel_transformer import convert_encoder

    manifest = load_manifest(experiment)
    backbone, dataset, _ = EXPERIMENTS[experiment]
    encoder = MODELS.build(released_encoder_cfg(backbone, dataset))
    parts = {prefix: official_state([prefix], seed='A', manifest=manifest) for prefix in ENCODER_PREFIXES}
    encoder.load_state_dict(convert_encoder(parts), strict=True)
    assert sum(p.numel() for p in encoder.parameters()) == sum(
        block_param_count(manifest, prefix) for prefix in ENCODER_PREFIXES
    )
