"""Voxel backbone: a 3D ResNet giving the voxel feature pyramid V0 / V1 / V2 (design stage 4)."""

from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor, nn

from .basic_block_3d import LaGSBasicBlock3D


@MODELS.register_module()
class VoxelFPN(BaseModule):
    """3D ResNet over the lifted volume, returning every stage: the voxel feature pyramid.

    Stage ``i`` is ``num_blocks[i]`` ``LaGSBasicBlock3D`` s with ``channels[i]`` channels, the
    first with stride ``strides[i]``. With the paper's defaults (blocks [1, 2, 4], channels
    [32, 64, 96], strides [1, 2, 2]) and a 200x200x16 input in the project layout
    ``(B, C, X, Y, Z)``:

    * V0 ``(B, 32, 200, 200, 16)`` (full resolution, the fine Gaussian stream samples it),
    * V1 ``(B, 64, 100, 100, 8)``,
    * V2 ``(B, 96, 50, 50, 4)`` (the coarse stream).

    It is the bottom-up pyramid only: the top-down fusion happens later, in the U-Net merge of
    the splatted volume with these levels (design stage 13), so none is done here.

    Args:
        in_channels: channels of the lifted volume (the depth head's context channels, 256).
        num_blocks / channels / strides: per-stage settings (see above).
        norm_cfg: mmcv norm config (``BN3d``).
        with_cp: gradient checkpointing in every block.
        shortcut_kernel: kernel size of the projection shortcuts (1: ResNet's 1x1x1, the default;
            3: the released LaGS ResNet3d's 3x3x3 ``downsample``).
        always_shortcut: give the first block of every stage a projection shortcut, even where stride 1
            and equal channels would allow the identity (the released model: True). Later blocks of a
            stage keep the identity either way.
    """

    def __init__(
        self,
        in_channels: int = 256,
        num_blocks: tuple[int, ...] = (1, 2, 4),
        channels: tuple[int, ...] = (32, 64, 96),
        strides: tuple[int, ...] = (1, 2, 2),
        norm_cfg: dict | None = None,
        with_cp: bool = False,
        init_cfg: dict | list | None = None,
        shortcut_kernel: int = 1,
        always_shortcut: bool = False,
    ) -> None:
        if init_cfg is None:
            init_cfg = [
                dict(type='Kaiming', layer='Conv3d'),
                dict(type='Constant', val=1, layer=['_BatchNorm', 'GroupNorm']),
            ]
        super().__init__(init_cfg=init_cfg)
        if not len(num_blocks) == len(channels) == len(strides) >= 1:
            raise ValueError(
                f'VoxelFPN: num_blocks {tuple(num_blocks)}, channels {tuple(channels)} and '
                f'strides {tuple(strides)} must have the same, non-zero length'
            )
        if min(num_blocks) < 1 or min(channels) < 1 or min(strides) < 1:
            raise ValueError(
                f'VoxelFPN: num_blocks {tuple(num_blocks)}, channels {tuple(channels)} and '
                f'strides {tuple(strides)} must all be >= 1'
            )
        self.out_channels = tuple(channels)
        self.strides = tuple(strides)
        self.stages = nn.ModuleList()
        prev = in_channels
        for blocks, chans, stride in zip(num_blocks, channels, strides):
            layers = [
                LaGSBasicBlock3D(
                    prev,
                    chans,
                    stride,
                    norm_cfg=norm_cfg,
                    with_cp=with_cp,
                    shortcut_kernel=shortcut_kernel,
                    always_shortcut=always_shortcut,
                )
            ]
            layers += [
                LaGSBasicBlock3D(chans, chans, 1, norm_cfg=norm_cfg, with_cp=with_cp)
                for _ in range(blocks - 1)
            ]
            self.stages.append(nn.Sequential(*layers))
            prev = chans

    def forward(self, volume: Tensor) -> tuple[Tensor, ...]:
        """``(B, C_in, X, Y, Z)`` -> ``(V0, V1, V2, ...)``, level ``i`` of shape
        ``(B, channels[i], X / prod(strides[:i+1]), ...)`` (ceil at odd sizes)."""
        if volume.dim() != 5:
            raise ValueError(f'VoxelFPN expects a (B, C, X, Y, Z) volume, got {tuple(volume.shape)}')
        outs = []
        x = volume
        for stage in self.stages:
            x = stage(x)
            outs.append(x)
        return tuple(outs)
