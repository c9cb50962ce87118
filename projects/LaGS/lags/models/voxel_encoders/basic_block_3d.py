"""3D residual basic block (two 3x3x3 convolutions), the unit of the voxel backbone."""

from functools import partial

from mmcv.cnn import ConvModule
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor, nn


@MODELS.register_module()
class LaGSBasicBlock3D(BaseModule):
    """``ReLU(BN(conv3(ReLU(BN(conv3(x))))) + shortcut(x))`` on ``(B, C, X, Y, Z)`` volumes.

    mmdet's ``BasicBlock`` is 2D only and mmdet3d has no dense 3D residual block (its 3D blocks
    are sparse-conv ones), so this is written here with mmcv ``ConvModule`` s (``Conv3d`` +
    configurable norm). The shortcut is the identity when shape is kept, otherwise a
    ``shortcut_kernel`` ^3 convolution (no bias) with ``stride`` + norm (the projection shortcut of
    ResNet); ``always_shortcut`` builds that projection even when the shape is kept.

    Args:
        in_channels / out_channels: channels in and out.
        stride: stride of the first convolution (and of the projection shortcut).
        norm_cfg: mmcv norm config (``BN3d``).
        with_cp: gradient checkpointing of the block (saves activation memory at 200x200x16).
        shortcut_kernel: odd kernel size of the projection shortcut (padding ``k // 2``): 1 (ResNet's
            1x1x1, the default) or 3 (the released LaGS ResNet3d's 3x3x3 ``downsample``).
        always_shortcut: build the projection shortcut even at stride 1 with equal channels (the
            released model's first block of every stage); False keeps the identity there.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        stride: int = 1,
        norm_cfg: dict | None = None,
        with_cp: bool = False,
        init_cfg: dict | list | None = None,
        shortcut_kernel: int = 1,
        always_shortcut: bool = False,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        if shortcut_kernel < 1 or shortcut_kernel % 2 == 0:
            raise ValueError(f'LaGSBasicBlock3D: shortcut_kernel must be odd and >= 1, got {shortcut_kernel}')
        # Every convolution of the block is a Conv3d + norm ConvModule.
        conv3d = partial(
            ConvModule,
            conv_cfg=dict(type='Conv3d'),
            norm_cfg=dict(type='BN3d') if norm_cfg is None else norm_cfg,
        )
        self.with_cp = with_cp
        self.conv1 = conv3d(in_channels, out_channels, 3, stride=stride, padding=1)
        self.conv2 = conv3d(out_channels, out_channels, 3, padding=1, act_cfg=None)
        self.shortcut = None
        if always_shortcut or stride != 1 or in_channels != out_channels:
            self.shortcut = conv3d(
                in_channels,
                out_channels,
                shortcut_kernel,
                stride=stride,
                padding=shortcut_kernel // 2,
                act_cfg=None,
            )
        self.relu = nn.ReLU(inplace=True)

    def _inner(self, x: Tensor) -> Tensor:
        identity = x if self.shortcut is None else self.shortcut(x)
        return self.conv2(self.conv1(x)) + identity

    def forward(self, x: Tensor) -> Tensor:
        """``(B, C_in, X, Y, Z)`` -> ``(B, C_out, ceil(X / s), ceil(Y / s), ceil(Z / s))``."""
        if self.with_cp and x.requires_grad:
            from torch.utils.checkpoint import checkpoint

            out = checkpoint(self._inner, x, use_reentrant=False)
        else:
            out = self._inner(x)
        return self.relu(out)
