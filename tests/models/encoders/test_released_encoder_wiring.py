"""The released encoder's wiring in :class:`LatentGaussianEncoder`: the two-stream transformer, MLP
query projections, penultimate-layer decoding, feature-only splat, the aggregate/fuse merge with its
voxel predictor and loss, serialized sampling and the decoder keypoints."""

from __future__ import annotations

import pytest
import torch
from mmdet3d.registry import MODELS

from lags.models.layers import LaGSHierarchicalGaussianTransformer
from lags.ops.serialize import serialize
from lags.structures import GridSpec
from tests.models.samples import batch_samples

from ._helpers import IMG_SHAPE, SMALL_RANGE, SMALL_VOXEL, small_scene

C = 32
SMALL = GridSpec(SMALL_RANGE, SMALL_VOXEL)
NUM_CLASSES = 18


def released_cfg(**overrides) -> dict:
    transformer = dict(
        type='LaGSHierarchicalGaussianTransformer',
        num_heads=4,
        img_channels=(C,),
        ffn_hidden=48,
        fine_window=16,
        num_points=2,
        smsa=dict(window=16),
        query_pos=dict(num_feats=8),
        ray_pos=dict(depth_bins=4, hidden_dims=16, depth_range=(1.0, 10.0)),
        image_pos=dict(num_feats=8, hidden_dims=16),
    )
    cfg = dict(
        type='LatentGaussianEncoder',
        streams=dict(
            fine=dict(level=0, in_channels=8, num_points=32, scale_range=(0.1, 1.5), query_proj=dict()),
            coarse=dict(level=2, in_channels=16, num_points=4, scale_range=(1.0, 3.0), query_proj=dict()),
        ),
        grid=SMALL,
        num_layers=3,
        embed_dims=C,
        num_classes=NUM_CLASSES,
        transformer=transformer,
        decode_layer=-2,
        splat_semantics=False,
        keypoint_feats='features',
        keypoint_coords='sampled',
        serialize_queries=dict(depth=8, order='hilbert'),
        merge=dict(
            type='LaGSVoxelAggregateFuse', pyramid_channels=(8, 12, 16), main_channels=C, out_channels=C
        ),
        loss_voxel=dict(type='LaGSVoxelCELoss', num_classes=NUM_CLASSES),
        coarse_stream='coarse',
    )
    cfg.update(overrides)
    return cfg


def _run(encoder, seed=0):
    pyramid, img_feats, lidar2img = small_scene(channels=C, seed=seed)
    gen = torch.Generator().manual_seed(seed)
    return encoder(pyramid, img_feats, lidar2img, IMG_SHAPE, generator=gen), pyramid


def test_released_encoder_forward_loss_backward():
    encoder = MODELS.build(released_cfg())
    assert isinstance(encoder.transformer, LaGSHierarchicalGaussianTransformer)
    assert not any(hasattr(encoder, gone) for gone in ('layers', 'smsa', 'input_projs', 'pos_embed'))
    out, pyramid = _run(encoder)
    assert out.voxel_feats.shape == (1, C, *SMALL.shape)
    assert out.voxel_logits.shape == (1, NUM_CLASSES, *SMALL.shape)
    assert out.semantic_probs is None
    assert out.gaussians.features.shape == (1, 36, C)
    coarse = encoder.stream_names.index('coarse')
    # the decoder's keypoints: decoded features e_i and the sampled voxel centres
    assert torch.equal(out.coarse_feats, out.gaussians.features[:, 32:])
    assert torch.equal(out.coarse_means, out.coords[coarse])
    labels = torch.randint(0, NUM_CLASSES, (1, *SMALL.shape))
    mask = torch.rand(1, *SMALL.shape) > 0.3
    losses = encoder.loss(out, batch_samples(gt_pano_sem=labels, mask_camera=mask))
    assert set(losses) == {'loss_voxel'}
    losses['loss_voxel'].backward()
    assert pyramid[0].grad is not None
    assert encoder.transformer.layers[0].fine_img_attn.value_proj.weight.grad is not None


def test_geometry_from_the_penultimate_layer_features_from_the_last():
    encoder = MODELS.build(released_cfg()).eval()
    captured = {}
    original = encoder._run_transformer

    def spy(*args, **kwargs):
        captured['layers'] = original(*args, **kwargs)
        return captured['layers']

    encoder._run_transformer = spy
    with torch.no_grad():
        out, _ = _run(encoder)
        fine = encoder.stream_names.index('fine')
        layers = captured['layers'][fine]
        expected = encoder.heads[fine](layers[-2], out.coords[fine], feature_query=layers[-1])
        for key in ('means', 'scales', 'opacities', 'semantic_logits', 'features'):
            assert torch.allclose(getattr(out.gaussians, key)[:, :32], expected[key]), key
        from_last = encoder.heads[fine](layers[-1], out.coords[fine])
        assert not torch.allclose(expected['scales'], from_last['scales'])
        assert torch.allclose(expected['features'], from_last['features'])


def test_serialized_sampling_is_sorted_along_the_curve():
    encoder = MODELS.build(released_cfg()).eval()
    with torch.no_grad():
        out, _ = _run(encoder)
    for coords in out.coords:
        cells = (SMALL.normalise(coords) * 256).long().clamp(0, 255)
        codes = serialize(cells.reshape(-1, 3), 8, 'hilbert')
        assert bool((codes[1:] >= codes[:-1]).all())


def test_bad_released_configs_raise():
    with pytest.raises(ValueError, match=r"streams.fine: missing \[\], unknown \['layer'\]"):
        cfg = released_cfg()
        cfg['streams']['fine']['layer'] = dict(type='LaGSHierarchicalGaussianLayer')
        MODELS.build(cfg)
    with pytest.raises(ValueError, match='loss_semantic needs'):
        MODELS.build(released_cfg(loss_semantic=dict(type='GaussianSemanticLoss')))
    with pytest.raises(ValueError, match='predict_semantics'):
        merge = dict(type='VoxelUNetMerge', pyramid_channels=(8, 12, 16), decoder_channels=(C, 12, 16))
        MODELS.build(released_cfg(merge=merge))
    with pytest.raises(ValueError, match='decode_layer'):
        MODELS.build(released_cfg(decode_layer=3))
    with pytest.raises(ValueError, match='keypoint_feats'):
        MODELS.build(released_cfg(keypoint_feats='nope'))
    with pytest.raises(ValueError, match='image levels'):
        cfg = released_cfg()
        cfg['transformer']['img_channels'] = (C, C)
        MODELS.build(cfg)
