"""The released ResNet3d's shortcut options of VoxelFPN / LaGSBasicBlock3D (3x3x3 projection on the first
block of every stage); the defaults keep the 1x1x1-where-needed shortcuts."""

import pytest
import torch
from mmdet3d.registry import MODELS


def test_defaults_keep_identity_and_1x1_shortcuts():
    fpn = MODELS.build(dict(type='VoxelFPN', in_channels=4, channels=(4, 6, 8)))
    assert fpn.stages[0][0].shortcut is None  # stride 1, equal channels: identity
    assert fpn.stages[1][0].shortcut.conv.kernel_size == (1, 1, 1)


def test_released_shortcuts():
    fpn = MODELS.build(
        dict(type='VoxelFPN', in_channels=4, channels=(4, 6, 8), shortcut_kernel=3, always_shortcut=True)
    )
    for stage, stride in zip(fpn.stages, (1, 2, 2)):
        short = stage[0].shortcut
        assert short is not None and short.conv.kernel_size == (3, 3, 3)
        assert short.conv.stride == (stride,) * 3 and short.conv.padding == (1, 1, 1)
        assert short.conv.bias is None and short.bn is not None
        assert all(block.shortcut is None for block in stage[1:])
    outs = fpn.eval()(torch.randn(1, 4, 8, 6, 4))
    assert [tuple(o.shape) for o in outs] == [(1, 4, 8, 6, 4), (1, 6, 4, 3, 2), (1, 8, 2, 2, 1)]


def test_released_parameter_count():
    """ResNet3d of the released model: 2,988,544 parameters (manifest ``voxel_backbone``)."""
    fpn = MODELS.build(dict(type='VoxelFPN', shortcut_kernel=3, always_shortcut=True))
    assert sum(p.numel() for p in fpn.parameters()) == 2_988_544


def test_even_shortcut_kernel_is_rejected():
    with pytest.raises(ValueError, match='shortcut_kernel'):
        MODELS.build(dict(type='LaGSBasicBlock3D', in_channels=4, out_channels=4, shortcut_kernel=2))
