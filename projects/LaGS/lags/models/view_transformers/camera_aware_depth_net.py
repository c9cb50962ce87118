"""Camera-aware depth head (BEVDepth style), the depth network of the released LaGS models.

The 17-value camera vector every camera's features are conditioned on is built by
:func:`depth_camera_params`: ``[fx, fy, cx, cy, skew]`` of the *augmented* image intrinsics (after
resize / crop) followed by the camera -> grid-frame extrinsic ``[:3, :4]`` read row by row
(``r00 r01 r02 t0 r10 ... t2``). No normalisation is applied besides the head's own BatchNorm1d.
The extrinsic is the **static calibrated** camera -> ego (the infos' ``cam2ego``; the data's
``cam2grid``), as released, not the camera -> ego at the LiDAR timestamp that the lifting uses.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from mmcv.cnn import ConvModule
from mmdet.models.backbones.resnet import BasicBlock
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor, nn

from .lss_geometry import camera_matrices

#: Length of the camera vector: 5 intrinsic values + the 3x4 extrinsic.
NUM_CAMERA_PARAMS = 17
#: (row, column) of fx, fy, cx, cy and skew in the intrinsic matrix.
_INTRINSIC_ENTRIES = ((0, 0), (1, 1), (0, 2), (1, 2), (0, 1))


def depth_camera_params(cam2img: Tensor, cam2frame: Tensor, img_aug_matrix: Tensor | None = None) -> Tensor:
    """The camera vector ``(B, N, 17)`` float64 of :class:`CameraAwareDepthNet`.

    Args:
        cam2img: ``(B, N, 3, 3)`` / ``(B, N, 4, 4)`` intrinsics of the original images (pixels).
        cam2frame: ``(B, N, 4, 4)`` camera -> grid-frame transform (metres; the static calibrated
            camera -> ego in the released models).
        img_aug_matrix: ``(B, N, 4, 4)`` / ``(B, N, 3, 3)`` original -> augmented pixels in the
            depth-scaled form of ``lss_geometry.py`` (the pipeline's ``img_aug_mat``), or ``None``
            for unaugmented images.

    Returns:
        ``[fx, fy, cx, cy, skew]`` of the augmented intrinsic ``K' = img_aug_matrix @ cam2img``
        followed by ``cam2frame[:3, :4]`` flattened row-major.

    Raises:
        ValueError: a matrix of the wrong shape, or not a depth-scaled pixel affine (names it).
    """
    extrinsic, intrinsic = camera_matrices(cam2img, cam2frame, img_aug_matrix)
    rows, cols = zip(*_INTRINSIC_ENTRIES)
    intrinsic_values = intrinsic[..., list(rows), list(cols)]
    return torch.cat([intrinsic_values, extrinsic[..., :3, :4].flatten(-2)], dim=-1)


class CameraGate(nn.Module):
    """Channel gate from the camera vector: ``x * sigmoid(excite(relu(squeeze(mlp(cam)))))``.

    ``mlp`` is Linear(P -> C), ReLU, Linear(C -> C); ``squeeze`` / ``excite`` are 1x1 convs
    ``C -> C`` with bias (no channel reduction, as released).

    Args:
        num_camera_params: length P of the camera vector (17).
        channels: feature channels C (256).
    """

    def __init__(self, num_camera_params: int, channels: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(num_camera_params, channels), nn.ReLU(inplace=True), nn.Linear(channels, channels)
        )
        self.squeeze = nn.Conv2d(channels, channels, 1)
        self.excite = nn.Conv2d(channels, channels, 1)

    def forward(self, x: Tensor, camera: Tensor) -> Tensor:
        """``x (M, C, h, w)``, ``camera (M, P)`` (normalised) -> ``(M, C, h, w)``."""
        gate = self.mlp(camera)[..., None, None]
        gate = self.excite(F.relu(self.squeeze(gate)))
        return x * torch.sigmoid(gate)


class DepthASPP(nn.Module):
    """Atrous spatial pyramid pooling of the depth branch.

    One conv-BN-ReLU branch per ``(kernel_size, dilation)`` (convs without bias, "same" padding),
    plus an image-pooling branch (global average pool, 1x1 conv-BN-ReLU, bilinear upsampling with
    ``align_corners=True``); the branches are concatenated in that order and fused by a 1x1
    conv-BN-ReLU, then dropout.

    Args:
        in_channels / hidden_channels / out_channels: widths (256 / 256 / 256).
        kernel_sizes / dilations: per-branch kernel sizes (odd) and dilations ((1, 3, 3, 3),
            (1, 6, 12, 18)).
        dropout: dropout probability after the fusion (0.5; off in eval).
        norm_cfg: mmcv norm config (``BN``).
    """

    def __init__(
        self,
        in_channels: int = 256,
        hidden_channels: int = 256,
        out_channels: int = 256,
        kernel_sizes: Sequence[int] = (1, 3, 3, 3),
        dilations: Sequence[int] = (1, 6, 12, 18),
        dropout: float = 0.5,
        norm_cfg: dict | None = None,
    ) -> None:
        super().__init__()
        if len(kernel_sizes) != len(dilations):
            raise ValueError(f'DepthASPP: {len(kernel_sizes)} kernel sizes but {len(dilations)} dilations')
        if any(k % 2 == 0 for k in kernel_sizes):
            raise ValueError(f'DepthASPP: kernel sizes must be odd, got {tuple(kernel_sizes)}')
        norm_cfg = dict(type='BN') if norm_cfg is None else norm_cfg
        self.branches = nn.ModuleList(
            ConvModule(
                in_channels,
                hidden_channels,
                k,
                padding=d * (k - 1) // 2,
                dilation=d,
                bias=False,
                norm_cfg=norm_cfg,
            )
            for k, d in zip(kernel_sizes, dilations)
        )
        self.image_pool = ConvModule(in_channels, hidden_channels, 1, bias=False, norm_cfg=norm_cfg)
        self.fuse = ConvModule(
            hidden_channels * (len(kernel_sizes) + 1), out_channels, 1, bias=False, norm_cfg=norm_cfg
        )
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: Tensor) -> Tensor:
        """``(M, C_in, h, w)`` -> ``(M, C_out, h, w)``."""
        feats = [branch(x) for branch in self.branches]
        pooled = self.image_pool(F.adaptive_avg_pool2d(x, 1))
        feats.append(F.interpolate(pooled, size=x.shape[-2:], mode='bilinear', align_corners=True))
        return self.dropout(self.fuse(torch.cat(feats, dim=1)))


@MODELS.register_module()
class CameraAwareDepthNet(BaseModule):
    """Depth / context head conditioned on each camera's intrinsics and extrinsics (BEVDepth).

    Per camera image (cameras are independent):

    1. ``stem``: 3x3 conv (with bias) ``in -> mid``, BN, ReLU;
    2. the camera vector ``(17,)`` (:func:`depth_camera_params`) through ``camera_norm``
       (BatchNorm1d);
    3. context: ``context_conv`` (1x1, ``mid -> context_channels``) of ``context_gate(x, cam)``;
    4. depth: ``depth_gate(x, cam)``, ``num_blocks`` mmdet ``BasicBlock`` s, :class:`DepthASPP`
       (``with_aspp``), ``depth_conv`` (1x1 with bias, ``mid -> num_bins``), softmax over bins.

    The view transformer passes the camera vector because of ``needs_camera_params = True``.

    Args:
        in_channels: channels of the neck feature map (paper 256).
        num_bins: depth bins (paper 92). Both have no default: :class:`LSSViewTransformer` injects
            its own, so the head and the lifting cannot disagree.
        mid_channels: hidden width (256).
        context_channels: channels of the context features (256).
        num_blocks: residual blocks of the depth branch (3).
        num_camera_params: length of the camera vector (17).
        with_aspp: use the ASPP after the residual blocks (True).
        aspp_kernel_sizes / aspp_dilations / aspp_dropout / aspp_hidden_channels: the ASPP's
            branches ((1, 3, 3, 3), (1, 6, 12, 18)), dropout (0.5) and width (``None``: mid).
        norm_cfg: mmcv norm config of the 2-D layers (``BN``).
    """

    #: :class:`LSSViewTransformer` passes ``camera_params`` to heads that set this.
    needs_camera_params = True

    def __init__(
        self,
        in_channels: int,
        num_bins: int,
        mid_channels: int = 256,
        context_channels: int = 256,
        num_blocks: int = 3,
        num_camera_params: int = NUM_CAMERA_PARAMS,
        with_aspp: bool = True,
        aspp_kernel_sizes: Sequence[int] = (1, 3, 3, 3),
        aspp_dilations: Sequence[int] = (1, 6, 12, 18),
        aspp_dropout: float = 0.5,
        aspp_hidden_channels: int | None = None,
        norm_cfg: dict | None = None,
        init_cfg: dict | list | None = None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        for name, value in (
            ('in_channels', in_channels),
            ('mid_channels', mid_channels),
            ('context_channels', context_channels),
            ('num_bins', num_bins),
            ('num_camera_params', num_camera_params),
        ):
            if int(value) != value or value < 1:
                raise ValueError(f'CameraAwareDepthNet: {name} must be a positive integer, got {value}')
        if num_blocks < 0:
            raise ValueError(f'CameraAwareDepthNet: num_blocks must be >= 0, got {num_blocks}')
        norm_cfg = dict(type='BN') if norm_cfg is None else norm_cfg
        self.num_bins = num_bins
        self.context_channels = context_channels
        self.num_camera_params = num_camera_params
        self.stem = ConvModule(in_channels, mid_channels, 3, padding=1, bias=True, norm_cfg=norm_cfg)
        self.camera_norm = nn.BatchNorm1d(num_camera_params)
        self.context_gate = CameraGate(num_camera_params, mid_channels)
        self.depth_gate = CameraGate(num_camera_params, mid_channels)
        self.context_conv = nn.Conv2d(mid_channels, context_channels, 1)
        self.depth_blocks = nn.Sequential(
            *[BasicBlock(mid_channels, mid_channels, norm_cfg=norm_cfg) for _ in range(num_blocks)]
        )
        self.aspp = (
            DepthASPP(
                mid_channels,
                aspp_hidden_channels or mid_channels,
                mid_channels,
                kernel_sizes=aspp_kernel_sizes,
                dilations=aspp_dilations,
                dropout=aspp_dropout,
                norm_cfg=norm_cfg,
            )
            if with_aspp
            else nn.Identity()
        )
        self.depth_conv = nn.Conv2d(mid_channels, num_bins, 1)

    def forward(self, feats: Tensor, camera_params: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Args:
            feats: ``(B, N, C_in, h, w)`` per-camera image features.
            camera_params: ``(B, N, 17)`` camera vectors (:func:`depth_camera_params`).

        Returns:
            ``depth``: ``(B, N, num_bins, h, w)`` probabilities (softmax over bins; float32, or the
            input dtype when that is wider);
            ``context``: ``(B, N, context_channels, h, w)``.
        """
        if feats.dim() != 5:
            raise ValueError(
                f'CameraAwareDepthNet expects (B, N, C, h, w) features, got {tuple(feats.shape)}'
            )
        batch_shape = tuple(feats.shape[:2])
        expected = batch_shape + (self.num_camera_params,)
        if camera_params is None or tuple(camera_params.shape) != expected:
            got = None if camera_params is None else tuple(camera_params.shape)
            raise ValueError(f'CameraAwareDepthNet needs camera_params of shape {expected}, got {got}')
        camera = self.camera_norm(camera_params.flatten(0, 1).to(feats.dtype))
        x = self.stem(feats.flatten(0, 1))
        context = self.context_conv(self.context_gate(x, camera))
        logits = self.depth_conv(self.aspp(self.depth_blocks(self.depth_gate(x, camera))))
        # Softmax in at least float32, also under autocast: D weights the lifted features.
        if logits.dtype in (torch.float16, torch.bfloat16):
            logits = logits.float()
        depth = torch.softmax(logits, dim=1)
        return depth.unflatten(0, batch_shape), context.unflatten(0, batch_shape)
