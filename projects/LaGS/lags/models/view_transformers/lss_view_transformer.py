"""Explicit image-to-voxel lifting (Lift-Splat-Shoot), paper Sec. III-A, stage 3 of the design."""

from collections.abc import Mapping, Sequence

import numpy as np
import torch
from mmdet3d.registry import MODELS
from mmdet3d.structures import Det3DDataSample
from mmengine.model import BaseModule
from torch import Tensor

from ...structures import GridSpec
from ..utils import inject_shared
from ..utils.sample_meta import stack_field
from .camera_aware_depth_net import depth_camera_params
from .depth_bins import DEPTH_BIN_ANCHORS, check_depth_bins, lifting_depths
from .lss_geometry import as_matrix4, image_to_frame, lss_frustum_points
from .lss_voxel_pool import (
    LSS_POOL_IMPLS,
    VOXEL_ROUNDINGS,
    LSSPoolingPlan,
    build_pooling_plan,
    lss_voxel_pool,
)

FRAMES = ('lidar', 'ego')
#: Where a feature cell's ray crosses its pixel block, in cells: the release's top-left corner
#: (``u = j * img_w / w``) or the block's centre.
CELL_ANCHORS = {'corner': 0.0, 'centre': 0.5}


def float32_grid_shape(grid: GridSpec) -> tuple[int, int, int]:
    """``((max - min) / voxel_size).to(int64)`` on float32 values, as the release sizes its volume.

    (The same division in float64 on the float32 values gives 199 for 80 m / 0.4 m.)
    """
    # numpy float32 scalars (IEEE float32 like the release's buffers; no torch tensor, so that a model
    # built under ``torch.device('meta')`` can still check its grid)
    lo, hi = np.float32(grid.min), np.float32(grid.max)
    size = (hi - lo) / np.float32(grid.voxel_size)
    return tuple(int(v) for v in size.astype(np.int64))


def pad_depth_to(gt_depth: Tensor, size: tuple[int, int]) -> Tensor:
    """Zero-pads (B, N, H, W) depth maps at the bottom / right to ``size`` = (H', W') pixels.

    The data preprocessor pads the images to ``pad_size_divisor``, so the feature grid covers more
    pixels than the loaded depth maps; the targets must cover the same pixels. 0 means "no LiDAR
    return", so the padding adds no supervision.

    Args:
        gt_depth: (B, N, H, W) metres (0 = none).
        size: (H', W') pixels, H' >= H and W' >= W (the feature grid times its stride).

    Returns:
        (B, N, H', W') depth maps.
    """
    pad_h, pad_w = size[0] - gt_depth.shape[-2], size[1] - gt_depth.shape[-1]
    if pad_h < 0 or pad_w < 0:
        raise ValueError(
            f'gt_depth {tuple(gt_depth.shape)} is larger than the {tuple(size)} pixels its depth '
            'prediction covers (the images and the depth maps must come from the same augmentation)'
        )
    return torch.nn.functional.pad(gt_depth, (0, pad_w, 0, pad_h)) if pad_h or pad_w else gt_depth


@MODELS.register_module()
class LSSViewTransformer(BaseModule):
    """Depth head + outer product ``P = F (x) D`` + voxel pooling into the (X, Y, Z) grid.

    Each camera's features go through the depth head (``CameraAwareDepthNet``), giving a distribution
    over ``num_bins`` depth bins and ``C`` context channels per feature cell. Every
    (cell, bin) pair is a pseudo point along the cell's pixel ray carrying ``depth_prob * context``;
    the points are summed into the voxels they fall in (a plain sum; ``collapse_z=False``: the full
    3D grid is kept). Points outside the grid are dropped, not clamped; points behind the camera
    cannot occur because ``depth_min > 0`` is enforced.

    The released lifting (``depth/lift.py``, ``utils/projection.py``, ``bev_pool_v2``), the default:

    * the ray of cell ``(r, c)`` passes through the **top-left corner** ``(c S, r S)`` of its pixel
      block (``cell_anchor='corner'``; ``'centre'`` uses ``((c + .5) S, (r + .5) S)``);
    * bin ``k``'s point sits at the bin **start** ``depth_min + k * step`` (``bin_anchor='start'``;
      ``'centre'`` uses the bin centre);
    * the frustum ``[u d, v d, d, 1]`` and its product with ``img2grid`` (``image_to_ego``) run in
      **float32** whatever the input dtype (``lss_geometry.py``);
    * voxel index ``((p - grid_min) / voxel_size).to(int64)`` in float32: **truncation toward zero**
      (``voxel_rounding='trunc'``: points up to one voxel below the grid's lower faces land in voxel
      0; ``'floor'`` drops them); the grid size is computed from float32 values too and must equal
      ``grid.shape``.

    The geometry comes from ``img2grid`` (``(B, N, 4, 4)``: augmented ``[u d, v d, d, 1]`` -> grid
    frame), which the data pipeline builds in float64 as ``inv(img_aug_mat @ cam2img @ grid2cam)``
    (``LaGSGridFrame``); without it :func:`image_to_frame` composes it from ``cam2img``,
    ``img_aug_matrix`` and the extrinsic of ``frame`` (``inverse(lidar2cam)`` for ``'lidar'``,
    ``cam2ego`` for ``'ego'``), then ``frame_aug_matrix``. Pooling runs in float32 (float64 inputs:
    float64), also under autocast.

    The pooling indices are computed once per call (per batch of camera geometry) by
    :meth:`build_plan`; pass ``plan=`` to reuse them across calls with unchanged cameras.

    Bin layout (``depth_bins.py``): ``bin_mode='uniform'`` (default, the paper's) splits
    [``depth_min``, ``depth_max``) into ``num_bins`` equal bins (92 over [1, 45] m: 0.478 m);
    ``'lid'`` uses linear-increasing widths. The depth head and the depth loss get ``num_bins`` /
    the layout from here (``inject_shared``: a different value in their configs raises, so the bins
    of head, lifting and loss can never differ).

    Camera-aware heads (class attribute ``needs_camera_params = True``, e.g.
    ``CameraAwareDepthNet``) also get the 17-value camera vector of :func:`depth_camera_params`:
    the augmented intrinsics (``cam2img`` after ``img_aug_matrix``) and ``cam2grid``, the **static
    calibrated** camera -> grid-frame transform (camera -> ego for the released models; not the
    camera -> ego at the LiDAR timestamp that ``img2grid`` uses).

    Args:
        grid: the voxel grid (``GridSpec`` or its config dict): range, voxel size and
            ``(X, Y, Z)`` shape of the output volume.
        in_channels: channels of the image feature map fed to the depth head (256).
        depth_head: overrides of the depth head (default type ``CameraAwareDepthNet``, the released
            head; its defaults: 256 hidden / 256 context channels).
        loss_depth: config of the depth loss (default ``LaGSDepthLoss``, weight 1.0).
        depth_min / depth_max / num_bins / bin_mode: the depth bins (1 m, 45 m, 92, 'uniform').
        downsample: stride of the feature map in augmented-image pixels (16).
        frame: which extrinsic the fallback geometry (no ``img2grid``) uses: ``'lidar'`` (needs
            ``lidar2cam``, grid-frame points -> camera) or ``'ego'`` (needs ``cam2ego``).
        cell_anchor: ``'corner'`` (release) or ``'centre'``, see above.
        bin_anchor: ``'start'`` (release) or ``'centre'``, see above.
        voxel_rounding: ``'trunc'`` (release) or ``'floor'``, see above.
        pool_impl: key of ``LSS_POOL_IMPLS`` (``'pytorch'``).
        pool_chunk_size: pseudo points per pooling chunk (memory ``chunk * C`` floats).
        with_loss: build the depth loss (``False`` for inference-only models).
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
        cell_anchor: str = 'corner',
        bin_anchor: str = 'start',
        voxel_rounding: str = 'trunc',
        pool_impl: str = 'pytorch',
        pool_chunk_size: int = 65536,
        with_loss: bool = True,
        init_cfg: dict | list | None = None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        check_depth_bins(depth_min, depth_max, num_bins, bin_mode)
        if frame not in FRAMES:
            raise ValueError(f'LSSViewTransformer: frame {frame!r} is unknown; allowed: {FRAMES}')
        if cell_anchor not in CELL_ANCHORS:
            raise ValueError(
                f'LSSViewTransformer: cell_anchor {cell_anchor!r} is unknown; allowed: {tuple(CELL_ANCHORS)}'
            )
        if bin_anchor not in DEPTH_BIN_ANCHORS:
            raise ValueError(
                f'LSSViewTransformer: bin_anchor {bin_anchor!r} is unknown; allowed: {DEPTH_BIN_ANCHORS}'
            )
        if voxel_rounding not in VOXEL_ROUNDINGS:
            raise ValueError(
                f'LSSViewTransformer: voxel_rounding {voxel_rounding!r} is unknown; '
                f'allowed: {VOXEL_ROUNDINGS}'
            )
        if pool_impl not in LSS_POOL_IMPLS:
            raise ValueError(
                f'LSSViewTransformer: pool_impl {pool_impl!r} is unknown; available: {tuple(LSS_POOL_IMPLS)}'
            )
        if int(downsample) != downsample or downsample < 1:
            raise ValueError(f'LSSViewTransformer: downsample must be a positive int, got {downsample}')
        self.grid = GridSpec.coerce(grid)
        if float32_grid_shape(self.grid) != self.grid.shape:
            raise ValueError(
                f'LSSViewTransformer: the grid {self.grid.range} / {self.grid.voxel_size} has '
                f'{float32_grid_shape(self.grid)} voxels in float32 arithmetic (as the release sizes the '
                f'volume) but {self.grid.shape} in GridSpec; choose a range that is a whole number of '
                'voxels in float32 too'
            )
        self.downsample = int(downsample)
        self.frame = frame
        self.cell_anchor = cell_anchor
        self.bin_anchor = bin_anchor
        self.voxel_rounding = voxel_rounding
        self.pool_impl = pool_impl
        self.pool_chunk_size = int(pool_chunk_size)
        self.num_bins = num_bins
        # Pseudo-point depths (D,) float32. A plain attribute, not a buffer, on purpose: model.half()
        # or .to(bfloat16) would round a floating buffer (44.52 m -> 44.5 m in bf16); the geometry
        # moves it to the device itself.
        self.bin_depths = lifting_depths(depth_min, depth_max, num_bins, bin_mode, bin_anchor)

        self.depth_head = MODELS.build(
            inject_shared(depth_head, 'CameraAwareDepthNet', in_channels=in_channels, num_bins=num_bins)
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

    @property
    def needs_camera_params(self) -> bool:
        """Whether the depth head takes the camera vector (then ``cam2img`` and ``cam2grid`` are needed)."""
        return bool(getattr(self.depth_head, 'needs_camera_params', False))

    def cam2frame(self, lidar2cam: Tensor | None = None, cam2ego: Tensor | None = None) -> Tensor:
        """Camera -> output frame transforms ``(B, N, 4, 4)`` float64 for the configured frame."""
        if self.frame == 'lidar':
            if lidar2cam is None:
                raise ValueError("LSSViewTransformer(frame='lidar') needs img2grid or lidar2cam (B, N, 4, 4)")
            mat = torch.as_tensor(lidar2cam)
            if mat.dim() != 4:
                raise ValueError(f'lidar2cam must have shape (B, N, 4, 4), got {tuple(mat.shape)}')
            return torch.linalg.inv(as_matrix4('lidar2cam', mat, tuple(mat.shape[:2])))
        if cam2ego is None:
            raise ValueError("LSSViewTransformer(frame='ego') needs img2grid or cam2ego (B, N, 4, 4)")
        mat = torch.as_tensor(cam2ego)
        if mat.dim() != 4:
            raise ValueError(f'cam2ego must have shape (B, N, 4, 4), got {tuple(mat.shape)}')
        return as_matrix4('cam2ego', mat, tuple(mat.shape[:2]))

    def camera_params(
        self, cam2img: Tensor | None, img_aug_matrix: Tensor | None = None, cam2grid: Tensor | None = None
    ) -> Tensor:
        """The depth head's camera vectors ``(B, N, 17)`` float64 (see :func:`depth_camera_params`).

        ``cam2grid``: ``(B, N, 4, 4)`` static calibrated camera -> grid frame (the data's ``cam2grid``).
        """
        if cam2img is None or cam2grid is None:
            raise ValueError(
                f'{type(self.depth_head).__name__} needs the camera vector: pass cam2img (B, N, 3|4, 3|4) '
                'and cam2grid (B, N, 4, 4), the static calibrated camera -> grid-frame transform '
                "(LaGSGridFrame writes 'cam2grid')"
            )
        return depth_camera_params(cam2img, cam2grid, img_aug_matrix)

    def image_to_grid(
        self,
        img2grid: Tensor | None = None,
        cam2img: Tensor | None = None,
        img_aug_matrix: Tensor | None = None,
        lidar2cam: Tensor | None = None,
        cam2ego: Tensor | None = None,
        frame_aug_matrix: Tensor | None = None,
    ) -> Tensor:
        """``(B, N, 4, 4)`` augmented ``[u d, v d, d, 1]`` -> grid frame: ``img2grid`` as given (the
        pipeline's float64 matrix; ``frame_aug_matrix`` applied on top), else composed in float64 from
        ``cam2img``, ``img_aug_matrix`` and the ``frame``'s extrinsic."""
        if img2grid is not None:
            if lidar2cam is not None or cam2ego is not None:
                raise ValueError(
                    'LSSViewTransformer: pass img2grid or the extrinsic (lidar2cam / cam2ego), not both'
                )
            mat = torch.as_tensor(img2grid)
            if mat.dim() != 4 or tuple(mat.shape[-2:]) != (4, 4):
                raise ValueError(f'img2grid must have shape (B, N, 4, 4), got {tuple(mat.shape)}')
            if frame_aug_matrix is None:
                return mat
            frame_aug = as_matrix4(
                'frame_aug_matrix', torch.as_tensor(frame_aug_matrix), tuple(mat.shape[:1])
            )
            return frame_aug.to(mat.device)[:, None] @ mat.to(torch.float64)
        if cam2img is None:
            raise ValueError(
                'LSSViewTransformer needs img2grid (B, N, 4, 4), or cam2img and lidar2cam / cam2ego'
            )
        cam2frame = self.cam2frame(lidar2cam=lidar2cam, cam2ego=cam2ego)
        return image_to_frame(cam2img, cam2frame, img_aug_matrix, frame_aug_matrix)

    def get_geometry(self, feat_size: tuple[int, int], **geometry: Tensor | None) -> Tensor:
        """Pseudo-point positions ``(B, N, D, h, w, 3)`` float32, metres of the grid frame;
        ``geometry`` as in :meth:`image_to_grid`."""
        img2grid = self.image_to_grid(**geometry)
        with torch.autocast(device_type=img2grid.device.type, enabled=False):
            return lss_frustum_points(
                img2grid,
                self.bin_depths,
                feat_size,
                self.downsample,
                cell_offset=CELL_ANCHORS[self.cell_anchor],
            )

    def build_plan(self, feat_size: tuple[int, int], **geometry: Tensor | None) -> LSSPoolingPlan:
        """Pooling indices for one batch of cameras; ``geometry`` as in :meth:`image_to_grid`."""
        points = self.get_geometry(feat_size, **geometry)
        return build_pooling_plan(points, self.grid, rounding=self.voxel_rounding)

    def lift(self, depth: Tensor, context: Tensor, plan: LSSPoolingPlan) -> Tensor:
        """``depth (B, N, D, h, w)``, ``context (B, N, C, h, w)`` -> volume ``(B, C, X, Y, Z)``
        (``channels_last_3d`` memory), summed in float32 (float64 if an input is float64), as the
        release's ``.float()`` inputs of ``bev_pool_v2``."""
        dtype = torch.promote_types(torch.promote_types(depth.dtype, context.dtype), torch.float32)
        with torch.autocast(device_type=context.device.type, enabled=False):
            return lss_voxel_pool(
                depth.to(dtype),
                context.to(dtype),
                plan,
                impl=self.pool_impl,
                chunk_size=self.pool_chunk_size,
            )

    def forward(
        self,
        img_feats: Tensor,
        *,
        cam2grid: Tensor | None = None,
        plan: LSSPoolingPlan | None = None,
        **geometry: Tensor | None,
    ) -> tuple[Tensor, Tensor]:
        """Lift multi-view image features to the voxel grid.

        Args:
            img_feats: ``(B, N, C_in, h, w)`` neck features at stride ``downsample``.
            cam2grid: ``(B, N, 4, 4)`` static calibrated camera -> grid frame (camera-aware heads).
            plan: precomputed pooling indices for this geometry (skips :meth:`build_plan`).
            **geometry: the camera matrices of :meth:`image_to_grid`: ``img2grid`` ``(B, N, 4, 4)``
                augmented ``[u d, v d, d, 1]`` -> grid frame (the pipeline's ``img2grid``, float64
                rounded to float32 once), or ``cam2img`` ``(B, N, 3, 3)`` / ``(B, N, 4, 4)`` intrinsics
                of the original images with ``img_aug_matrix`` ``(B, N, 4, 4)`` original -> augmented
                pixels (or ``None``) and ``lidar2cam`` / ``cam2ego`` ``(B, N, 4, 4)``, whichever
                ``frame`` needs; ``frame_aug_matrix`` ``(B, 4, 4)`` grid frame -> augmented grid frame,
                or ``None``. A camera-aware depth head also reads ``cam2img`` and ``img_aug_matrix``.

        Returns:
            ``volume``: ``(B, C, X, Y, Z)`` lifted features (C = context channels), float32;
            ``depth``: ``(B, N, D, h, w)`` depth probabilities, for :meth:`loss`.
        """
        if img_feats.dim() != 5:
            raise ValueError(
                f'LSSViewTransformer expects img_feats (B, N, C, h, w), got {tuple(img_feats.shape)}'
            )
        if self.needs_camera_params:
            camera = self.camera_params(geometry.get('cam2img'), geometry.get('img_aug_matrix'), cam2grid)
            depth, context = self.depth_head(img_feats, camera.to(img_feats.device))
        else:
            depth, context = self.depth_head(img_feats)
        if plan is None:
            plan = self.build_plan(tuple(img_feats.shape[-2:]), **geometry)
        return self.lift(depth, context, plan), depth

    def loss(self, depth: Tensor, batch_data_samples: Sequence[Det3DDataSample]) -> dict[str, Tensor]:
        """``{'loss_depth': ...}`` of ``depth (B, N, D, h, w)`` against each sample's ``gt_depth``
        (N, H, W) metres (``LaGSPointsToDepth``), zero-padded to the (h, w) * ``downsample`` pixels the
        prediction covers (the images' padding)."""
        if self.loss_depth is None:
            raise RuntimeError('LSSViewTransformer was built with with_loss=False')
        gt_depth = stack_field(batch_data_samples, 'gt_depth', depth.device, 'LaGSPointsToDepth')
        size = (depth.shape[-2] * self.downsample, depth.shape[-1] * self.downsample)
        return {'loss_depth': self.loss_depth(depth, pad_depth_to(gt_depth, size))}
