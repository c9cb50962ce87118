"""LatentGaussianEncoder at test size on its one path (the released transformer): outputs, loss,
gradients, the one-stream configuration, the coarse-stream choice and the paper configs."""

import math
import os.path as osp

import pytest
import torch
from mmdet3d.registry import MODELS
from mmengine.config import Config

from lags.models.encoders import EncoderOutput, GaussianEncoder, Gaussians, LatentGaussianEncoder
from lags.models.layers import FINE_ONLY_OPS, LaGSMultiViewDeformableCrossAttention, SMSALayer
from lags.structures import GridSpec
from tests.models.samples import batch_samples

from ._helpers import IMG_SHAPE, SMALL_RANGE, SMALL_VOXEL, camera_lidar2img, small_scene

C = 32
SMALL = GridSpec(SMALL_RANGE, SMALL_VOXEL)
CONFIGS = osp.join(osp.dirname(osp.dirname(osp.dirname(osp.dirname(osp.abspath(__file__))))), 'configs')
PAPER_MODEL = osp.join(CONFIGS, 'lags', 'lags-2s_v99_8xb1-12e_occ3d-nus-panoptic-stage1.py')
ONE_STREAM_MODEL = osp.join(CONFIGS, 'ablations', 'lags-1s-8192-4l_stage1.py')


def paper_encoder_cfg(path: str = PAPER_MODEL, **overrides) -> dict:
    """``model.encoder`` of a paper config with the grid the detector would hand it."""
    model = Config.fromfile(path).model.to_dict()
    cfg = model['encoder']
    cfg.update(grid=model['grid'], **overrides)
    return cfg


def fine_stream(num_points=64):
    return dict(level=0, in_channels=8, num_points=num_points, scale_range=(0.1, 1.5))


def coarse_stream(num_points=4):
    return dict(level=2, in_channels=16, num_points=num_points, scale_range=(1.0, 3.0))


def small_transformer():
    """The released transformer at test widths (the image channels are the scene's C)."""
    return dict(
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


def small_cfg(type_name='LatentGaussianEncoder', streams=None, num_layers=2, **kw):
    return dict(
        **kw,
        type=type_name,
        streams=dict(fine=fine_stream(), coarse=coarse_stream()) if streams is None else streams,
        num_layers=num_layers,
        embed_dims=C,
        transformer=small_transformer(),
        merge=dict(pyramid_channels=(8, 12, 16), out_channels=C, predictor_channels=8),
        loss_semantic=dict(type='GaussianSemanticLoss'),
        loss_voxel=dict(type='LaGSVoxelCELoss', num_classes=18),
        grid=SMALL,
    )


def random_labels(seed=0):
    gen = torch.Generator().manual_seed(seed)
    labels = torch.randint(0, 18, (1, 16, 16, 4), generator=gen)
    mask = torch.rand(1, 16, 16, 4, generator=gen) > 0.3
    return labels, mask


def perturb_deformable_attention(enc):
    # Deformable attention starts with query-independent offsets and weights (mmcv's init), which
    # would zero the gradient of the layers in front of it; perturb them to check all the wiring.
    for module in enc.modules():
        if isinstance(module, LaGSMultiViewDeformableCrossAttention):
            torch.nn.init.normal_(module.attention_weights.weight, std=0.1)
            torch.nn.init.normal_(module.sampling_offsets.weight, std=0.1)


def test_small_encoder_outputs_and_gradients():
    torch.manual_seed(0)
    enc = MODELS.build(small_cfg())
    perturb_deformable_attention(enc)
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
    # the released keypoints: the coarse stream's decoded features at its sampled voxel centres
    assert out.coarse_feats.shape == (1, 4, C) and out.coarse_means.shape == (1, 4, 3)
    torch.testing.assert_close(out.coarse_feats, g.features[:, 64:])
    torch.testing.assert_close(out.coarse_means, out.coords[1])
    scales = g.scales
    assert ((scales[:, :64] >= 0.1) & (scales[:, :64] <= 1.5)).all()
    assert ((scales[:, 64:] >= 1.0) & (scales[:, 64:] <= 3.0)).all()
    # Splatted class probabilities plus free (1 - occupancy) form a distribution.
    total = out.semantic_probs.sum(1) + 1 - out.occupancy
    torch.testing.assert_close(total, torch.ones_like(total), atol=1e-4, rtol=0)
    assert out.occupancy.max() > 0.1

    labels, mask = random_labels()
    assert out.voxel_logits.shape == (1, 18, 16, 16, 4)
    losses = enc.loss(out, batch_samples(gt_pano_sem=labels, mask_camera=mask))
    assert set(losses) == {'loss_gaussian_sem', 'loss_voxel'}
    loss = losses['loss_gaussian_sem'] + losses['loss_voxel']
    assert torch.isfinite(loss) and loss > 0
    (loss + out.voxel_feats.square().mean()).backward()
    for name, t in [(f'V{i}', v) for i, v in enumerate(pyramid)] + [('img_feats', img_feats[0])]:
        assert t.grad is not None and t.grad.abs().sum() > 0, f'no gradient reaches {name}'
    no_grad = [n for n, p in enc.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert not no_grad, f'parameters without gradient: {no_grad}'


def test_one_path_no_compact_modules():
    enc = MODELS.build(small_cfg())
    for gone in ('layers', 'smsa', 'pos_embed', 'input_projs'):
        assert not hasattr(enc, gone), gone
    top = {k.split('.')[0] for k in enc.state_dict()}
    assert top == {'query_projs', 'transformer', 'heads', 'merge'}
    assert enc.transformer.stream_names == ('coarse', 'fine')  # (coarse_stream, the other)
    for removed in ('layer', 'use_smsa', 'smsa', 'pos_embed'):
        with pytest.raises((TypeError, ValueError), match=removed):
            if removed == 'layer':
                streams = dict(fine=dict(fine_stream(), layer=dict()), coarse=coarse_stream())
                MODELS.build(small_cfg(streams=streams))
            else:
                MODELS.build(small_cfg(**{removed: None}))


def test_design_name_is_registered_and_sampling_is_seeded():
    enc = MODELS.build(small_cfg('GaussianEncoder')).eval()  # no dropout: only the sampling is random
    assert isinstance(enc, GaussianEncoder) and isinstance(enc, LatentGaussianEncoder)
    pyramid, img_feats, lidar2img = small_scene(channels=C)
    a = enc(pyramid, img_feats, lidar2img, IMG_SHAPE, generator=torch.Generator().manual_seed(1))
    b = enc(pyramid, img_feats, lidar2img, IMG_SHAPE, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a.voxel_feats, b.voxel_feats)
    torch.testing.assert_close(a.gaussians.means, b.gaussians.means)


def test_single_stream_is_the_fine_ops_of_the_transformer():
    torch.manual_seed(0)
    enc = MODELS.build(small_cfg(streams=dict(fine=fine_stream(48)), num_layers=1, decode_layer=-1))
    perturb_deformable_attention(enc)
    assert not enc.provides_coarse_gaussians and enc.transformer.stream_names == ('fine',)
    layer_ops = {k.split('.')[3] for k in enc.state_dict() if k.startswith('transformer.layers.')}
    assert layer_ops == set(FINE_ONLY_OPS)
    assert not any(isinstance(m, SMSALayer) for m in enc.modules())
    assert enc.transformer.ray_pos_embed is None and enc.transformer.image_pos_embed is None
    pyramid, img_feats, lidar2img = small_scene(channels=C)
    out = enc(pyramid, img_feats, lidar2img, IMG_SHAPE)
    assert out.gaussians.stream_sizes == [48] and out.gaussians.stream_names == ['fine']
    assert out.coarse_feats is None and out.coarse_means is None
    assert out.voxel_feats.shape == (1, C, 16, 16, 4)
    labels, mask = random_labels()
    (
        sum(enc.loss(out, batch_samples(gt_pano_sem=labels, mask_camera=mask)).values())
        + out.voxel_feats.square().mean()
    ).backward()
    no_grad = [n for n, p in enc.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert not no_grad, f'parameters without gradient: {no_grad}'
    with pytest.raises(ValueError, match='one layer: decode_layer=-1'):
        MODELS.build(small_cfg(streams=dict(fine=fine_stream(48)), num_layers=1))


def test_the_coarse_stream_is_chosen_by_name():
    enc = MODELS.build(small_cfg(coarse_stream='fine'))
    # the named stream runs the transformer's coarse ops and gives the decoder its keypoints
    assert enc.transformer.stream_names == ('fine', 'coarse')
    pyramid, img_feats, lidar2img = small_scene(channels=C)
    out = enc(pyramid, img_feats, lidar2img, IMG_SHAPE)
    assert out.coarse_feats.shape == (1, 64, C)
    torch.testing.assert_close(out.coarse_means, out.coords[0])
    with pytest.raises(ValueError, match="coarse_stream='mid' is not one of the streams"):
        MODELS.build(small_cfg(coarse_stream='mid'))


@pytest.mark.parametrize(
    'points,layers',
    [((2048,), 4), ((4096,), 4), ((8192,), 1), ((512, 2048), 4), ((512, 4096), 2), ((512, 8192), 4)],
)
def test_paper_ablations_are_config_edits(points, layers):
    *coarse, fine = points
    if coarse:
        cfg = paper_encoder_cfg(num_layers=layers)
    else:
        cfg = paper_encoder_cfg(ONE_STREAM_MODEL, num_layers=layers, decode_layer=-1 if layers == 1 else -2)
    cfg['streams']['fine']['num_points'] = fine
    with torch.device('meta'):
        enc = MODELS.build(cfg)
    assert len(enc.transformer.layers) == layers
    assert [s.num_points for s in enc.samplers] == [fine, *coarse]
    assert enc.transformer.stream_names == (('coarse', 'fine') if coarse else ('fine',))
    assert enc.provides_coarse_gaussians == bool(coarse)


def test_the_paper_config_builds_the_paper_encoder():
    with torch.device('meta'):
        enc = MODELS.build(paper_encoder_cfg())
    tr = enc.transformer
    assert (
        len(tr.layers) == 4
        and enc.embed_dims == 256
        and isinstance(tr.layers[0].cross_stream_attn, SMSALayer)
    )
    assert [s.num_points for s in enc.samplers] == [8192, 512] and enc.stream_levels == (0, 2)
    layer = tr.layers[0]
    assert layer.fine_self_attn.window == 1024 and layer.cross_stream_attn.window == 1024
    sca = layer.fine_img_attn
    assert (sca.num_levels, sca.num_heads, sca.num_points) == (1, 8, 8)
    assert layer.fine_ffn.fc_in.out_features == 512
    assert [h.scale_range for h in enc.heads] == [(0.1, 1.5), (1.0, 3.0)]
    assert enc.splatter.grid.shape == (200, 200, 16) and enc.splatter.cutoff is None  # release: no cutoff
    assert enc.loss_semantic.loss_weight == 10.0 and enc.stream_names == ('fine', 'coarse')
    assert (enc.decode_layer, enc.keypoint_feats, enc.keypoint_coords) == (-2, 'features', 'sampled')
    assert enc.serialize_queries == dict(depth=8, order='hilbert')


def test_bad_configs_raise():
    with pytest.raises(ValueError, match=r"streams.fine: missing \['in_channels'"):
        LatentGaussianEncoder(streams=dict(fine=dict(level=0)), grid=SMALL)
    with pytest.raises(ValueError, match='non-empty dict'):
        LatentGaussianEncoder(streams=[fine_stream()], grid=SMALL)
    with pytest.raises(ValueError, match='one or two streams'):
        MODELS.build(small_cfg(streams=dict(a=fine_stream(), b=fine_stream(), c=coarse_stream())))
    with pytest.raises(ValueError, match='free_class'):
        MODELS.build(small_cfg(free_class=18))
    with pytest.raises(ValueError, match='serialize_queries'):
        MODELS.build(small_cfg(serialize_queries=dict(bits=8)))
    with pytest.raises(ValueError, match='stream_names'):
        cfg = small_cfg()
        cfg['transformer']['stream_names'] = ('fine', 'coarse')  # the encoder's order is (coarse, fine)
        MODELS.build(cfg)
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
    mask = torch.ones(1, 200, 200, 16, dtype=torch.bool)
    losses = enc.loss(out, batch_samples(gt_pano_sem=labels, mask_camera=mask))
    loss = losses['loss_gaussian_sem'] + losses['loss_voxel']
    assert torch.isfinite(loss) and loss > 0
    (loss + out.voxel_feats.mean()).backward()
    for t in pyramid + img_feats:
        assert t.grad is not None and torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0
