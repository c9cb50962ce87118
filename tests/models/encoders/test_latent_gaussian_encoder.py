import math
import os.path as osp

import pytest
import torch
from mmdet3d.registry import MODELS
from mmengine.config import Config

from lags.models.encoders import EncoderOutput, GaussianEncoder, Gaussians, LatentGaussianEncoder
from lags.models.layers import (
    LaGSCoarseStreamLayer,
    LaGSFineStreamLayer,
    LaGSSpatialCrossAttention,
    SMSALayer,
)
from lags.structures import GridSpec

from ._helpers import IMG_SHAPE, SMALL_RANGE, SMALL_VOXEL, camera_lidar2img, small_scene

C = 32
SMALL = GridSpec(SMALL_RANGE, SMALL_VOXEL)
PAPER_GRID = GridSpec((-40.0, -40.0, -1.0, 40.0, 40.0, 5.4), (0.4, 0.4, 0.4))
PAPER_MODEL = osp.join(
    osp.dirname(osp.dirname(osp.dirname(osp.dirname(osp.abspath(__file__))))),
    'configs',
    '_base_',
    'models',
    'lags_compact.py',
)


def paper_encoder_cfg(**overrides) -> dict:
    """``model.encoder`` of the paper config with the grid the detector would hand it."""
    cfg = Config.fromfile(PAPER_MODEL).model.encoder.to_dict()
    cfg.update(grid=PAPER_GRID, **overrides)
    return cfg


def fine_stream(num_points=64):
    layer = dict(
        type='LaGSFineStreamLayer',
        num_heads=4,
        window=16,
        ffn_channels=48,
        sca_cfg=dict(num_heads=4, num_points=2),
    )
    return dict(level=0, in_channels=8, num_points=num_points, scale_range=(0.1, 1.5), layer=layer)


def coarse_stream(num_points=4):
    layer = dict(type='LaGSCoarseStreamLayer', num_heads=4, ffn_channels=48, num_cams=2)
    return dict(level=2, in_channels=16, num_points=num_points, scale_range=(1.0, 3.0), layer=layer)


def small_cfg(type_name='LatentGaussianEncoder', streams=None, num_layers=2, **kw):
    return dict(
        **kw,
        type=type_name,
        streams=dict(fine=fine_stream(), coarse=coarse_stream()) if streams is None else streams,
        num_layers=num_layers,
        embed_dims=C,
        smsa=dict(num_heads=4, window=16),
        pos_embed=dict(num_frequencies=4),
        merge=dict(pyramid_channels=(8, 12, 16), decoder_channels=(C, 12, 16)),
        loss_semantic=dict(type='GaussianSemanticLoss'),
        grid=SMALL,
    )


def random_labels(seed=0):
    gen = torch.Generator().manual_seed(seed)
    labels = torch.randint(0, 18, (1, 16, 16, 4), generator=gen)
    mask = torch.rand(1, 16, 16, 4, generator=gen) > 0.3
    return labels, mask


def test_small_encoder_outputs_and_gradients():
    torch.manual_seed(0)
    enc = MODELS.build(small_cfg())
    # Deformable attention starts with query-independent offsets and weights (mmcv's init), which
    # would zero the gradient of the norm in front of it; perturb them to check all the wiring.
    for module in enc.modules():
        if isinstance(module, LaGSSpatialCrossAttention):
            torch.nn.init.normal_(module.attn.attention_weights.weight, std=0.1)
    pyramid, img_feats, lidar2img = small_scene(channels=C)
    out = enc(pyramid, img_feats, lidar2img, IMG_SHAPE)
    assert isinstance(out, EncoderOutput) and isinstance(out.gaussians, Gaussians)
    assert out.voxel_feats.shape == (1, C, 16, 16, 4)
    assert out.occupancy.shape == (1, 16, 16, 4)
    assert out.semantic_probs.shape == (1, 17, 16, 16, 4)
    g = out.gaussians
    assert g.stream_sizes == [64, 4] and g.stream_names == ['fine', 'coarse']
    assert g.means.shape == (1, 68, 3) and g.features.shape == (1, 68, C)
    assert g.semantic_logits.shape == (1, 68, 17) and g.opacities.shape == (1, 68)
    assert out.coarse_feats.shape == (1, 4, C) and out.coarse_means.shape == (1, 4, 3)
    torch.testing.assert_close(out.coarse_means, g.means[:, 64:])
    torch.testing.assert_close(out.coarse_feats, out.queries[1])
    scales = g.scales
    assert ((scales[:, :64] >= 0.1) & (scales[:, :64] <= 1.5)).all()
    assert ((scales[:, 64:] >= 1.0) & (scales[:, 64:] <= 3.0)).all()
    # Splatted class probabilities plus free (1 - occupancy) form a distribution.
    total = out.semantic_probs.sum(1) + 1 - out.occupancy
    torch.testing.assert_close(total, torch.ones_like(total), atol=1e-4, rtol=0)
    assert out.occupancy.max() > 0.1

    labels, mask = random_labels()
    losses = enc.loss(out, labels, mask)
    assert set(losses) == {'loss_gaussian_sem'}
    loss = losses['loss_gaussian_sem']
    assert torch.isfinite(loss) and loss > 0
    (loss + out.voxel_feats.square().mean()).backward()
    for name, t in [(f'V{i}', v) for i, v in enumerate(pyramid)] + [('img_feats', img_feats[0])]:
        assert t.grad is not None and t.grad.abs().sum() > 0, f'no gradient reaches {name}'
    no_grad = [n for n, p in enc.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert not no_grad, f'parameters without gradient: {no_grad}'


def test_design_name_is_registered_and_sampling_is_seeded():
    enc = MODELS.build(small_cfg('GaussianEncoder'))
    assert isinstance(enc, GaussianEncoder) and isinstance(enc, LatentGaussianEncoder)
    pyramid, img_feats, lidar2img = small_scene(channels=C)
    a = enc(pyramid, img_feats, lidar2img, IMG_SHAPE, generator=torch.Generator().manual_seed(1))
    b = enc(pyramid, img_feats, lidar2img, IMG_SHAPE, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a.voxel_feats, b.voxel_feats)
    torch.testing.assert_close(a.gaussians.means, b.gaussians.means)


def test_single_stream_config_has_no_smsa_and_no_coarse_output():
    enc = MODELS.build(small_cfg(streams=dict(fine=fine_stream(48)), num_layers=1))
    assert enc.smsa is None and len(enc.layers) == 1 and not enc.provides_coarse_gaussians
    pyramid, img_feats, lidar2img = small_scene(channels=C)
    out = enc(pyramid, img_feats, lidar2img, IMG_SHAPE)
    assert out.gaussians.stream_sizes == [48]
    assert out.coarse_feats is None and out.coarse_means is None
    assert out.voxel_feats.shape == (1, C, 16, 16, 4)


def test_the_coarse_stream_is_chosen_by_name():
    enc = MODELS.build(small_cfg(coarse_stream='fine'))
    pyramid, img_feats, lidar2img = small_scene(channels=C)
    out = enc(pyramid, img_feats, lidar2img, IMG_SHAPE)
    assert out.coarse_feats.shape == (1, 64, C)
    torch.testing.assert_close(out.coarse_means, out.gaussians.means[:, :64])
    with pytest.raises(ValueError, match="coarse_stream='mid' is not one of the streams"):
        MODELS.build(small_cfg(coarse_stream='mid'))


@pytest.mark.parametrize(
    'points,layers',
    [((2048,), 4), ((4096,), 4), ((8192,), 1), ((512, 2048), 4), ((512, 4096), 2), ((512, 8192), 4)],
)
def test_paper_ablations_are_edits_of_one_key(points, layers):
    cfg = paper_encoder_cfg(num_layers=layers)
    *coarse, fine = points
    cfg['streams']['fine']['num_points'] = fine
    if not coarse:
        del cfg['streams']['coarse']
    enc = MODELS.build(cfg)
    assert len(enc.layers) == layers and all(len(row) == len(points) for row in enc.layers)
    assert [s.num_points for s in enc.samplers] == [fine, *coarse]
    assert (enc.smsa is None) == (len(points) == 1)


def test_the_paper_config_builds_the_paper_encoder():
    enc = MODELS.build(paper_encoder_cfg())
    assert len(enc.layers) == 4 and enc.embed_dims == 256 and isinstance(enc.smsa[0], SMSALayer)
    fine, coarse = enc.layers[0]
    assert isinstance(fine, LaGSFineStreamLayer) and isinstance(coarse, LaGSCoarseStreamLayer)
    assert [s.num_points for s in enc.samplers] == [8192, 512] and enc.stream_levels == (0, 2)
    wsa = fine.self_attn
    assert (wsa.window, wsa.serialize_depth, wsa.serialize_order) == (1024, 8, 'hilbert')
    sca = fine.cross_attn.attn
    assert (sca.num_levels, sca.num_heads, sca.num_points) == (1, 8, 8)
    assert fine.ffn.layers[0][0].out_features == 512
    assert enc.smsa[0].attn.window == 1024
    assert [h.scale_range for h in enc.heads] == [(0.1, 1.5), (1.0, 3.0)]
    assert enc.splatter.grid.shape == (200, 200, 16) and enc.splatter.cutoff is None  # release: no cutoff
    assert enc.loss_semantic.loss_weight == 10.0 and enc.stream_names == ('fine', 'coarse')


def test_bad_configs_raise():
    with pytest.raises(ValueError, match=r"streams.fine: missing \['in_channels'"):
        LatentGaussianEncoder(streams=dict(fine=dict(level=0)), grid=SMALL)
    with pytest.raises(ValueError, match='non-empty dict'):
        LatentGaussianEncoder(streams=[fine_stream()], grid=SMALL)
    with pytest.raises(ValueError, match='free_class'):
        MODELS.build(small_cfg(free_class=18))
    enc = MODELS.build(small_cfg())
    pyramid, img_feats, lidar2img = small_scene(channels=C)
    with pytest.raises(ValueError, match='pyramid'):
        enc(pyramid[:1], img_feats, lidar2img, IMG_SHAPE)


def surround_lidar2img(num_cams=6, img_shape=(320, 800)):
    mats = [
        camera_lidar2img(2 * math.pi * i / num_cams, focal=600.0, img_shape=img_shape)
        for i in range(num_cams)
    ]
    return torch.stack(mats)[None]


@pytest.mark.full_size
def test_paper_configuration_forward_backward_on_cpu():
    torch.manual_seed(0)
    enc = MODELS.build(paper_encoder_cfg())
    pyramid = [
        torch.randn(1, 32, 200, 200, 16, requires_grad=True),
        torch.randn(1, 64, 100, 100, 8, requires_grad=True),
        torch.randn(1, 96, 50, 50, 4, requires_grad=True),
    ]
    img_feats = [torch.randn(1, 6, 256, 20, 50, requires_grad=True)]
    out = enc(pyramid, img_feats, surround_lidar2img(), (320, 800))
    assert out.voxel_feats.shape == (1, 256, 200, 200, 16)
    assert out.gaussians.stream_sizes == [8192, 512]
    assert out.coarse_feats.shape == (1, 512, 256)
    labels = torch.randint(0, 18, (1, 200, 200, 16))
    loss = enc.loss(out, labels, torch.ones(1, 200, 200, 16, dtype=torch.bool))['loss_gaussian_sem']
    assert torch.isfinite(loss) and loss > 0
    (loss + out.voxel_feats.mean()).backward()
    for t in pyramid + img_feats:
        assert t.grad is not None and torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0
