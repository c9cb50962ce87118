"""Explicit image-to-voxel lifting (Lift-Splat-Shoot), paper Sec. III-A, stage 3 of the design."""

from collections.abc import Mapping

import torch
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor

from ...structures import GridSpec
from ..utils import inject_shared
from .camera_aware_depth_net import depth_camera_params
from .depth_bins import check_depth_bins, depth_bin_centres
from .lss_geometry import as_matrix4, lss_frustum_points
from .lss_voxel_pool import LSS_POOL_IMPLS, LSSPoolingPlan, build_pooling_plan, lss_voxel_pool

FRAMES = ('lidar', 'ego')


@MODELS.register_module()
class LSSViewTransformer(BaseModule):
    """Depth head + outer product ``P = F (x) D`` + voxel pooling into the (X, Y, Z) grid.

    Each camera's features go through the depth head (``LaGSDepthHead``), giving a distribution
    over ``num_bins`` depth bins and ``C`` context channels per feature cell. Every
    (cell, bin) pair is a pseudo point at the bin-centre depth along the cell's pixel ray, carrying
    ``depth_prob * context``; the points are summed into the voxels they fall in
    (``collapse_z=False``: the full 3D grid is kept). Points outside the grid are dropped, not
    clamped; points behind the camera cannot occur because ``depth_min > 0`` is enforced.

    Geometry (``lss_geometry.py``): the feature cell ``(r, c)`` sits at the augmented pixel
    ``((c + 0.5) * downsample, (r + 0.5) * downsample)``; ``img_aug_matrix`` (original -> augmented
    pixels) is inverted, the original pixel is back-projected with ``cam2img`` at the bin depth
    (camera ``z``), moved to the output frame with ``inverse(lidar2cam)`` (``frame='lidar'``, the
    project's convention) or ``cam2ego`` (``frame='ego'``), then through ``frame_aug_matrix``.
    Geometry runs in float64 and pooling in float32, also under autocast.

    The pooling indices are computed once per call (per batch of camera geometry) by
    :meth:`build_plan`; pass ``plan=`` to reuse them across calls with unchanged cameras.

    Bin layout (``depth_bins.py``): ``bin_mode='uniform'`` (default, the paper's) splits
    [``depth_min``, ``depth_max``) into ``num_bins`` equal bins (92 over [1, 45] m: 0.478 m);
    ``'lid'`` uses linear-increasing widths. The depth head and the depth loss get ``num_bins`` /
    the layout from here (``inject_shared``: a different value in their configs raises, so the bins
    of head, lifting and loss can never differ).

    Camera-aware heads (class attribute ``needs_camera_params = True``, e.g.
    ``CameraAwareDepthNet``) also get the 17-value camera vector of :func:`depth_camera_params`:
    the augmented intrinsics (``cam2img`` after ``img_aug_matrix``) and the camera -> output-frame extrinsic
    (:meth:`cam2frame`; ``frame_aug_matrix`` is not part of it).

    Args:
        in_channels: channels of the image feature map fed to the depth head (256).
        depth_head: config of the depth head (default ``LaGSDepthHead`` 256 hidden / 256 context).
        loss_depth: config of the depth loss (default ``LaGSDepthLoss``, weight 1.0).
        with_loss: build the depth loss (``False`` for inference-only models).
        grid: the voxel grid (``GridSpec`` or its config dict): range, voxel size and
            ``(X, Y, Z)`` shape of the output volume.
        depth_min / depth_max / num_bins / bin_mode: the depth bins (1 m, 45 m, 92, 'uniform').
        downsample: stride of the feature map in augmented-image pixels (16).
        frame: which extrinsic moves camera points into the output frame: ``'lidar'`` (needs
            ``lidar2cam``) or ``'ego'`` (needs ``cam2ego``).
        pool_impl: key of ``LSS_POOL_IMPLS`` (``'pytorch'``).
        pool_chunk_size: pseudo points per pooling chunk (memory ``chunk * C`` floats).
    """

    def __init__(
        self,
        grid: GridSpec | Mapping,
        in_channels: int = 256,
        depth_head: dict | None = None,
        loss_depth: dict | None = None,
        depth_min: float = 1.0,
        depth_max: float = 45.0,
        num_bins: int = 92,
        bin_mode: str = 'uniform',
        downsample: int = 16,
        frame: str = 'lidar',
        pool_impl: str = 'pytorch',
        pool_chunk_size: int = 65536,
        with_loss: bool = True,
        init_cfg: dict | list | None = None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        check_depth_bins(depth_min, depth_max, num_bins, bin_mode)
        if frame not in FRAMES:
            raise ValueError(f'LSSViewTransformer: frame {frame!r} is unknown; allowed: {FRAMES}')
        if pool_impl not in LSS_POOL_IMPLS:
            raise ValueError(
                f'LSSViewTransformer: pool_impl {pool_impl!r} is unknown; available: {tuple(LSS_POOL_IMPLS)}'
            )
        if int(downsample) != downsample or downsample < 1:
            raise ValueError(f'LSSViewTransformer: downsample must be a positive int, got {downsample}')
        self.grid = GridSpec.coerce(grid)
        self.downsample = int(downsample)
        self.frame = frame
        self.pool_impl = pool_impl
        self.pool_chunk_size = int(pool_chunk_size)
        self.num_bins = num_bins
        # Bin depths (D,) float64. A plain attribute, not a buffer, on purpose: model.half() or
        # .to(bfloat16) would round a floating buffer (44.76 m -> 44.75 m in bf16); geometry moves
        # it to the device itself.
        self.depth_centres = depth_bin_centres(depth_min, depth_max, num_bins, bin_mode)

        head_cfg = dict(mid_channels=256, context_channels=256) if depth_head is None else depth_head
        self.depth_head = MODELS.build(
            inject_shared(head_cfg, 'LaGSDepthHead', in_channels=in_channels, num_bins=num_bins)
        )
        self.out_channels = self.depth_head.context_channels
        self.loss_depth = None
        if with_loss:
            loss_cfg = dict(loss_weight=1.0) if loss_depth is None else loss_depth
            self.loss_depth = MODELS.build(
                inject_shared(
                    loss_cfg,
                    'LaGSDepthLoss',
                    depth_min=depth_min,
                    depth_max=depth_max,
                    num_bins=num_bins,
                    bin_mode=bin_mode,
                    downsample=self.downsample,
                )
            )

    def cam2frame(self, lidar2cam: Tensor | None = None, cam2ego: Tensor | None = None) -> Tensor:
        """Camera -> output frame transforms ``(B, N, 4, 4)`` float64 for the configured frame."""
        if self.frame == 'lidar':
            if lidar2cam is None:
                raise ValueError("LSSViewTransformer(frame='lidar') needs lidar2cam (B, N, 4, 4)")
            mat = torch.as_tensor(lidar2cam)
            if mat.dim() != 4:
                raise ValueError(f'lidar2cam must have shape (B, N, 4, 4), got {tuple(mat.shape)}')
            return torch.linalg.inv(as_matrix4('lidar2cam', mat, tuple(mat.shape[:2])))
        if cam2ego is None:
            raise ValueError("LSSViewTransformer(frame='ego') needs cam2ego (B, N, 4, 4)")
        mat = torch.as_tensor(cam2ego)
        if mat.dim() != 4:
            raise ValueError(f'cam2ego must have shape (B, N, 4, 4), got {tuple(mat.shape)}')
        return as_matrix4('cam2ego', mat, tuple(mat.shape[:2]))

    def camera_params(
        self,
        cam2img: Tensor,
        img_aug_matrix: Tensor | None = None,
        lidar2cam: Tensor | None = None,
        cam2ego: Tensor | None = None,
    ) -> Tensor:
        """The depth head's camera vectors ``(B, N, 17)`` float64 (see :func:`depth_camera_params`)."""
        return depth_camera_params(
            cam2img, self.cam2frame(lidar2cam=lidar2cam, cam2ego=cam2ego), img_aug_matrix
        )

    def get_geometry(
        self,
        feat_size: tuple[int, int],
        cam2img: Tensor,
        img_aug_matrix: Tensor | None = None,
        lidar2cam: Tensor | None = None,
        cam2ego: Tensor | None = None,
        frame_aug_matrix: Tensor | None = None,
    ) -> Tensor:
        """Pseudo-point positions ``(B, N, D, h, w, 3)`` float64, metres of the output frame."""
        cam2frame = self.cam2frame(lidar2cam=lidar2cam, cam2ego=cam2ego)
        with torch.autocast(device_type=cam2frame.device.type, enabled=False):
            return lss_frustum_points(
                cam2img=torch.as_tensor(cam2img),
                cam2frame=cam2frame,
                depth_centres=self.depth_centres,
                feat_size=feat_size,
                downsample=self.downsample,
                img_aug_matrix=None if img_aug_matrix is None else torch.as_tensor(img_aug_matrix),
                frame_aug_matrix=(None if frame_aug_matrix is None else torch.as_tensor(frame_aug_matrix)),
            )

    def build_plan(self, feat_size: tuple[int, int], **geometry: Tensor | None) -> LSSPoolingPlan:
        """Pooling indices for one batch of cameras; ``geometry`` as in :meth:`get_geometry`."""
        points = self.get_geometry(feat_size, **geometry)
        return build_pooling_plan(points, self.grid.min, self.grid.voxel_size, self.grid.shape)

    def lift(self, depth: Tensor, context: Tensor, plan: LSSPoolingPlan) -> Tensor:
        """``depth (B, N, D, h, w)``, ``context (B, N, C, h, w)`` -> volume ``(B, C, X, Y, Z)``
        float32 (``channels_last_3d`` memory)."""
        with torch.autocast(device_type=context.device.type, enabled=False):
            return lss_voxel_pool(
                depth.float(),
                context.float(),
                plan,
                impl=self.pool_impl,
                chunk_size=self.pool_chunk_size,
            )

    def forward(
        self,
        img_feats: Tensor,
        cam2img: Tensor,
        img_aug_matrix: Tensor | None = None,
        lidar2cam: Tensor | None = None,
        cam2ego: Tensor | None = None,
        frame_aug_matrix: Tensor | None = None,
        plan: LSSPoolingPlan | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Lift multi-view image features to the voxel grid.

        Args:
            img_feats: ``(B, N, C_in, h, w)`` neck features at stride ``downsample``.
            cam2img: ``(B, N, 3, 3)`` / ``(B, N, 4, 4)`` intrinsics of the original images.
            img_aug_matrix: ``(B, N, 4, 4)`` original -> augmented pixels, or ``None``.
            lidar2cam / cam2ego: ``(B, N, 4, 4)``, whichever ``frame`` needs.
            frame_aug_matrix: ``(B, 4, 4)`` output frame -> augmented frame, or ``None``.
            plan: precomputed pooling indices for this geometry (skips :meth:`build_plan`).

        Returns:
            ``volume``: ``(B, C, X, Y, Z)`` lifted features (C = context channels), float32;
            ``depth``: ``(B, N, D, h, w)`` depth probabilities, for :meth:`loss`.
        """
        if img_feats.dim() != 5:
            raise ValueError(
                f'LSSViewTransformer expects img_feats (B, N, C, h, w), got {tuple(img_feats.shape)}'
            )
        if getattr(self.depth_head, 'needs_camera_params', False):
            camera = self.camera_params(cam2img, img_aug_matrix, lidar2cam=lidar2cam, cam2ego=cam2ego)
            depth, context = self.depth_head(img_feats, camera.to(img_feats.device))
        else:
            depth, context = self.depth_head(img_feats)
        if plan is None:
            plan = self.build_plan(
                tuple(img_feats.shape[-2:]),
                cam2img=cam2img,
                img_aug_matrix=img_aug_matrix,
                lidar2cam=lidar2cam,
                cam2ego=cam2ego,
                frame_aug_matrix=frame_aug_matrix,
            )
        return self.lift(depth, context, plan), depth

    def loss(self, depth: Tensor, gt_depth: Tensor) -> dict[str, Tensor]:
        """``{'loss_depth': ...}`` from ``depth (B, N, D, h, w)`` and ``gt_depth (B, N, H, W)``."""
        if self.loss_depth is None:
            raise RuntimeError('LSSViewTransformer was built with with_loss=False')
        return {'loss_depth': self.loss_depth(depth, gt_depth)}
