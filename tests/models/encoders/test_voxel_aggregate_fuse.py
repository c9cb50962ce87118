"""LaGSVoxelAggregateFuse: the released model's U-Net aggregate + fuse + voxel predictor merge."""

import pytest
import torch
from mmdet3d.registry import MODELS

from lags.models.encoders import LaGSVoxelAggregateFuse

from ._helpers import IMG_SHAPE, small_scene
from .test_latent_gaussian_encoder import C, small_cfg


def small_merge(**kw) -> LaGSVoxelAggregateFuse:
    cfg = dict(
        type='LaGSVoxelAggregateFuse',
        pyramid_channels=(8, 12, 16),
        main_channels=20,
        out_channels=24,
        num_classes=5,
        predictor_channels=6,
    )
    cfg.update(kw)
    return MODELS.build(cfg)


def test_shapes_and_every_input_matters():
    pyramid, _, _ = small_scene()
    main = torch.randn(1, 20, 16, 16, 4, requires_grad=True)
    merge = small_merge()
    assert merge.num_classes == 5
    fused = merge(main, pyramid)
    assert fused.shape == (1, 24, 16, 16, 4)
    assert merge.aggregate(pyramid).shape == (1, 24, 16, 16, 4)
    logits = merge.predict_semantics(fused)
    assert logits.shape == (1, 5, 16, 16, 4)
    logits.square().sum().backward()
    for name, t in [('main', main)] + [(f'V{i}', v) for i, v in enumerate(pyramid)]:
        assert t.grad is not None and t.grad.abs().sum() > 0, f'{name} does not reach the output'


def test_released_layout():
    """Default sizes: up blocks 96->64 and 128->32, output conv 64->256, fuse 512->256, 256->18."""
    merge = LaGSVoxelAggregateFuse()
    assert merge.up_blocks[1][0].conv.weight.shape == (96, 64, 3, 3, 3)  # ConvTranspose3d: [in, out, k...]
    assert merge.up_blocks[1][1].conv.weight.shape == (64, 64, 2, 2, 2)
    assert merge.up_blocks[0][0].conv.weight.shape == (128, 32, 3, 3, 3)
    assert merge.output_conv.conv.weight.shape == (256, 64, 1, 1, 1) and merge.output_conv.norm is None
    assert merge.fuse[0].conv.weight.shape == (256, 512, 1, 1, 1) and merge.fuse[0].conv.bias is not None
    assert merge.fuse[1].conv.weight.shape == (256, 256, 3, 3, 3) and merge.fuse[1].norm is None
    assert isinstance(merge.predictor.act, torch.nn.Softplus)
    assert merge.predictor.logits.weight.shape == (18, 64, 1, 1, 1)


def test_single_level_pyramid():
    merge = small_merge(pyramid_channels=(8,))
    out = merge(torch.randn(1, 20, 4, 4, 2), [torch.randn(1, 8, 4, 4, 2)])
    assert out.shape == (1, 24, 4, 4, 2) and len(merge.up_blocks) == 0


def test_rejects_bad_inputs():
    pyramid, _, _ = small_scene()
    merge = small_merge()
    with pytest.raises(ValueError, match='main volume'):
        merge(torch.zeros(1, 20, 8, 8, 2), pyramid)
    with pytest.raises(ValueError, match='main must be'):
        merge(torch.zeros(1, 19, 16, 16, 4), pyramid)
    with pytest.raises(ValueError, match='expected 3 pyramid levels'):
        merge(torch.zeros(1, 20, 16, 16, 4), pyramid[:2])
    with pytest.raises(ValueError, match='pyramid level 1 must be'):
        merge(torch.zeros(1, 20, 16, 16, 4), [pyramid[0], pyramid[2], pyramid[2]])


def test_odd_grid_sizes_are_named():
    """A 15-voxel axis gives an 8-voxel level 1, which the k2 s2 transposed conv brings back to 16."""
    merge = small_merge()
    pyramid = [torch.zeros(1, 8, 15, 16, 4), torch.zeros(1, 12, 8, 8, 2), torch.zeros(1, 16, 4, 4, 1)]
    with pytest.raises(ValueError, match=r'upsamples to \(16, 16, 4\), but level 0 is \(15, 16, 4\)'):
        merge(torch.zeros(1, 20, 15, 16, 4), pyramid)


def test_rejects_bad_config():
    with pytest.raises(ValueError, match='up_channels'):
        small_merge(up_channels=(8,))
    with pytest.raises(ValueError, match='fuse_kernel'):
        small_merge(fuse_kernel=2)
    with pytest.raises(ValueError, match='up_kernel'):
        small_merge(up_kernel=0)
    with pytest.raises(ValueError, match='at least one level'):
        small_merge(pyramid_channels=())


def test_drop_in_merge_of_the_latent_gaussian_encoder():
    """The encoder injects ``main_channels=embed_dims`` and calls ``merge(splatted, pyramid)``."""
    torch.manual_seed(0)
    merge = dict(type='LaGSVoxelAggregateFuse', pyramid_channels=(8, 12, 16), out_channels=C, num_classes=5)
    enc = MODELS.build(small_cfg() | dict(merge=merge))
    assert isinstance(enc.merge, LaGSVoxelAggregateFuse) and enc.merge.main_channels == C
    pyramid, img_feats, lidar2img = small_scene(channels=C)
    out = enc(pyramid, img_feats, lidar2img, IMG_SHAPE)
    assert out.voxel_feats.shape == (1, C, 16, 16, 4)
    assert enc.merge.predict_semantics(out.voxel_feats).shape == (1, 5, 16, 16, 4)
