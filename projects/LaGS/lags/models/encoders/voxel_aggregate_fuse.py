"""The released LaGS merge of the splatted Gaussian volume with the voxel pyramid (stage 13).

A 3-D U-Net decodes the voxel backbone's pyramid coarse-to-fine into one full-resolution volume, which
is concatenated with the splatted Gaussian features and fused by two convolutions into the final
volume V; a small per-voxel head predicts semantic logits from V.
"""

import warnings
from collections import OrderedDict
from collections.abc import Sequence

import torch
from mmcv.cnn import ConvModule
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor, nn


@MODELS.register_module()
class LaGSVoxelAggregateFuse(BaseModule):
    """U-Net aggregation of the pyramid, fusion with ``main`` and the voxel semantic predictor.

    With pyramid levels V_0..V_L (V_0 full resolution, each level half the size of the one before) the
    aggregation runs from the coarsest level down::

        u_L     = up_blocks[L-1](V_L)
        u_l     = up_blocks[l-1](cat(u_{l+1}, V_l))        for l = L-1 .. 1
        A       = ReLU(output_conv(cat(u_1, V_0)))          # 1x1x1 conv with bias, no norm

    where ``up_blocks[l-1]`` is a ConvTranspose3d k3 s1 p1 (bias) + norm + ReLU, then a
    ConvTranspose3d k2 s2 (bias) + norm + ReLU that doubles each axis (``up_kernel`` / ``up_ratio``;
    the upsampled features come *before* the skip in every concatenation). Then::

        V      = fuse(cat(A, main))       # 1x1x1 conv (bias) + norm + ReLU, 3x3x3 conv (bias) + ReLU
        logits = predictor(V)             # 1x1x1 conv, Softplus, 1x1x1 conv

    A k2 s2 transposed conv gives exactly twice the coarser size, so every pyramid level must be exactly
    half of the next finer one (``1 / up_ratio`` in general): even sizes down the pyramid, as for the
    paper's 200x200x16 grid. Other sizes (the backbone's stride-2 convs round odd sizes up) raise a
    ``ValueError``; the released model cannot run on them either. ``output_padding`` cannot help: a
    k2 s2 transposed conv only reaches ``2 n`` or ``2 n + 1``, never the ``2 n - 1`` an odd level needs.

    Args:
        pyramid_channels: channels of V_0..V_L (paper: 32, 64, 96).
        main_channels: channels of ``main``, the splatted Gaussian features (256).
        out_channels: channels of the aggregate A and of the fused volume V (256).
        up_channels: output channels of ``up_blocks[0..L-1]``, i.e. of the upsampled features at the
            resolution of levels 0..L-1; None: ``pyramid_channels[:-1]`` (paper: 32, 64).
        up_kernel: odd kernel size of each up block's first, size-keeping transposed conv (3, padding
            ``k // 2``).
        up_ratio: kernel size = stride of each up block's upsampling transposed conv, i.e. the size
            ratio of neighbouring pyramid levels (2).
        fuse_kernel: odd kernel size of the second fuse convolution (3, padding ``k // 2``).
        num_classes: semantic classes of the predictor, free included (nuScenes 18, Waymo 16).
        predictor_channels: hidden channels of the predictor (64).
        norm_cfg: mmcv norm config of the up blocks and the first fuse convolution (``BN3d``).
        init_cfg: mmengine init config.
    """

    def __init__(
        self,
        pyramid_channels: Sequence[int] = (32, 64, 96),
        main_channels: int = 256,
        out_channels: int = 256,
        up_channels: Sequence[int] | None = None,
        up_kernel: int = 3,
        up_ratio: int = 2,
        fuse_kernel: int = 3,
        num_classes: int = 18,
        predictor_channels: int = 64,
        norm_cfg: dict | None = None,
        init_cfg: dict | list | None = None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        pyramid_channels = tuple(int(c) for c in pyramid_channels)
        num_levels = len(pyramid_channels)
        if num_levels < 1:
            raise ValueError('LaGSVoxelAggregateFuse: pyramid_channels must name at least one level')
        up_channels = pyramid_channels[:-1] if up_channels is None else tuple(int(c) for c in up_channels)
        if len(up_channels) != num_levels - 1:
            raise ValueError(
                f'LaGSVoxelAggregateFuse: up_channels {up_channels} must have {num_levels - 1} entries '
                f'for pyramid_channels {pyramid_channels}'
            )
        for name, kernel in (('up_kernel', up_kernel), ('fuse_kernel', fuse_kernel)):
            if kernel < 1 or kernel % 2 == 0:
                raise ValueError(f'LaGSVoxelAggregateFuse: {name} must be odd and >= 1, got {kernel}')
        if up_ratio < 1:
            raise ValueError(f'LaGSVoxelAggregateFuse: up_ratio must be >= 1, got {up_ratio}')
        self.up_kernel = up_kernel
        self.up_ratio = up_ratio
        norm_cfg = dict(type='BN3d') if norm_cfg is None else norm_cfg
        self.pyramid_channels = pyramid_channels
        self.main_channels = main_channels
        self.out_channels = out_channels
        self.num_classes = num_classes

        # The released model keeps the conv biases in front of its norms; mmcv warns about that.
        with warnings.catch_warnings():
            warnings.filterwarnings('ignore', message='Unnecessary conv bias before batch/instance norm')
            self._build_layers(pyramid_channels, up_channels, fuse_kernel, predictor_channels, norm_cfg)

    def _build_layers(
        self,
        pyramid_channels: tuple[int, ...],
        up_channels: tuple[int, ...],
        fuse_kernel: int,
        predictor_channels: int,
        norm_cfg: dict,
    ) -> None:
        relu = dict(type='ReLU', inplace=True)
        deconv = dict(type='deconv3d')
        conv = dict(type='Conv3d')
        num_levels = len(pyramid_channels)
        out_channels, main_channels = self.out_channels, self.main_channels
        # up_blocks[l - 1] reads level l (plus the upsampled level l + 1) and writes at level l - 1.
        self.up_blocks = nn.ModuleList()
        for level in range(1, num_levels):
            in_ch = pyramid_channels[level] + (up_channels[level] if level < num_levels - 1 else 0)
            out_ch = up_channels[level - 1]
            self.up_blocks.append(
                nn.Sequential(
                    ConvModule(
                        in_ch,
                        out_ch,
                        self.up_kernel,
                        padding=self.up_kernel // 2,
                        bias=True,
                        conv_cfg=deconv,
                        norm_cfg=norm_cfg,
                        act_cfg=relu,
                    ),
                    ConvModule(
                        out_ch,
                        out_ch,
                        self.up_ratio,
                        stride=self.up_ratio,
                        bias=True,
                        conv_cfg=deconv,
                        norm_cfg=norm_cfg,
                        act_cfg=relu,
                    ),
                )
            )
        finest_in = pyramid_channels[0] + (up_channels[0] if num_levels > 1 else 0)
        self.output_conv = ConvModule(finest_in, out_channels, 1, bias=True, conv_cfg=conv, act_cfg=relu)
        self.fuse = nn.Sequential(
            ConvModule(
                out_channels + main_channels,
                out_channels,
                1,
                bias=True,
                conv_cfg=conv,
                norm_cfg=norm_cfg,
                act_cfg=relu,
            ),
            ConvModule(
                out_channels,
                out_channels,
                fuse_kernel,
                padding=fuse_kernel // 2,
                bias=True,
                conv_cfg=conv,
                act_cfg=relu,
            ),
        )
        self.predictor = nn.Sequential(
            OrderedDict(
                hidden=nn.Conv3d(out_channels, predictor_channels, 1),
                act=nn.Softplus(),
                logits=nn.Conv3d(predictor_channels, self.num_classes, 1),
            )
        )

    def aggregate(self, pyramid: Sequence[Tensor]) -> Tensor:
        """U-Net decoding of the pyramid.

        Args:
            pyramid: V_0..V_L, level ``l`` of shape (B, pyramid_channels[l], X_l, Y_l, Z_l) with
                ``(X_l, Y_l, Z_l) = up_ratio * (X_{l+1}, Y_{l+1}, Z_{l+1})``.

        Returns:
            Tensor: A, (B, out_channels, X_0, Y_0, Z_0).
        """
        if len(pyramid) != len(self.pyramid_channels):
            raise ValueError(
                f'LaGSVoxelAggregateFuse: expected {len(self.pyramid_channels)} pyramid levels, got '
                f'{len(pyramid)}'
            )
        for level, (volume, channels) in enumerate(zip(pyramid, self.pyramid_channels)):
            if volume.dim() != 5 or volume.shape[1] != channels:
                raise ValueError(
                    f'LaGSVoxelAggregateFuse: pyramid level {level} must be (B, {channels}, X, Y, Z), '
                    f'got {tuple(volume.shape)}'
                )
        up = None
        for level in range(len(pyramid) - 1, 0, -1):
            x = pyramid[level] if up is None else torch.cat([up, pyramid[level]], 1)
            up = self.up_blocks[level - 1](x)
            finer = tuple(pyramid[level - 1].shape[2:])
            if tuple(up.shape[2:]) != finer:
                raise ValueError(
                    f'LaGSVoxelAggregateFuse: level {level} {tuple(pyramid[level].shape[2:])} upsamples to '
                    f'{tuple(up.shape[2:])}, but level {level - 1} is {finer}: each level must be exactly '
                    f'1/{self.up_ratio} the size of the next finer one (grid sizes divisible down the '
                    'pyramid)'
                )
        x = pyramid[0] if up is None else torch.cat([up, pyramid[0]], 1)
        return self.output_conv(x)

    def forward(self, main: Tensor, pyramid: Sequence[Tensor]) -> Tensor:
        """Fused volume V.

        Args:
            main: (B, main_channels, X_0, Y_0, Z_0) splatted Gaussian features.
            pyramid: V_0..V_L (see :meth:`aggregate`).

        Returns:
            Tensor: V, (B, out_channels, X_0, Y_0, Z_0).
        """
        if main.dim() != 5 or main.shape[1] != self.main_channels:
            raise ValueError(
                f'LaGSVoxelAggregateFuse: main must be (B, {self.main_channels}, X, Y, Z), '
                f'got {tuple(main.shape)}'
            )
        if len(pyramid) and main.shape[2:] != pyramid[0].shape[2:]:
            raise ValueError(
                f'LaGSVoxelAggregateFuse: main volume {tuple(main.shape)} does not match pyramid level 0 '
                f'{tuple(pyramid[0].shape)}'
            )
        return self.fuse(torch.cat([self.aggregate(pyramid), main], 1))

    def predict_semantics(self, volume: Tensor) -> Tensor:
        """Per-voxel semantic logits of the fused volume.

        Args:
            volume: V, (B, out_channels, X, Y, Z).

        Returns:
            Tensor: (B, num_classes, X, Y, Z) logits.
        """
        return self.predictor(volume)
