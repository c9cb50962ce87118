"""The whole image-to-voxel front end on the six real demo images (stages 1-4 of the design)."""

import numpy as np
import pytest
import torch
from mmdet3d.registry import MODELS
from torch import nn

import lags  # noqa: F401  (registration)
from tests.models.samples import batch_samples

from ._demo import aug_matrix, load_demo, load_images, load_lidar_xyz, sparse_depth

PAPER_RANGE = (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4)


class FrontEnd(nn.Module):
    """backbone -> neck (one stride-16 level) -> LSS lifting -> voxel pyramid, built from configs."""

    def __init__(self, backbone: dict, neck: dict, view_transformer: dict, voxel_backbone: dict):
        super().__init__()
        self.backbone = MODELS.build(backbone)
        self.neck = MODELS.build(neck)
        self.view_transformer = MODELS.build(view_transformer)
        self.voxel_backbone = MODELS.build(voxel_backbone)

    def forward(self, imgs, **geometry):
        bsz, ncam = imgs.shape[:2]
        feats = self.neck(self.backbone(imgs.flatten(0, 1)))[0]
        feats = feats.unflatten(0, (bsz, ncam))
        volume, depth = self.view_transformer(feats, **geometry)
        return self.voxel_backbone(volume), volume, depth


def _real_inputs(demo_dir: str, scale: float, crop_y: int, out_hw: tuple[int, int]):
    calib = load_demo(demo_dir)
    aug = aug_matrix(scale, (0.0, float(crop_y)))
    imgs = torch.from_numpy(load_images(calib['img_paths'], scale, (0, crop_y), out_hw))[None]
    xyz = load_lidar_xyz(calib['lidar_path'])
    gt_depth = np.stack(
        [sparse_depth(xyz, calib['lidar2cam'][n], calib['cam2img'][n], aug, out_hw) for n in range(6)]
    )
    # the depth head's camera vector takes the static calibration camera -> LiDAR grid frame, as
    # LaGSGridFrame writes it (cam2grid)
    cam2grid = np.linalg.inv(calib['lidar2ego']) @ calib['cam2ego']
    geometry = dict(
        cam2img=torch.from_numpy(calib['cam2img'])[None],
        lidar2cam=torch.from_numpy(calib['lidar2cam'])[None],
        img_aug_matrix=torch.from_numpy(np.broadcast_to(aug, (6, 4, 4)).copy())[None],
        cam2grid=torch.from_numpy(cam2grid)[None],
    )
    return imgs, geometry, torch.from_numpy(gt_depth)[None]


def test_gradients_reach_backbone_depth_head_and_voxel_backbone(nuscenes_demo_dir):
    """Small channels on the real 6 views at 64x160 (a 4x10 feature map), the paper's bins and
    extent at 0.8 m voxels (100x100x8; the 0.4 m grid runs in the full-size test)."""
    torch.manual_seed(0)
    imgs, geometry, gt_depth = _real_inputs(nuscenes_demo_dir, 0.1, 26, (64, 160))
    model = FrontEnd(
        backbone=dict(
            type='VoVNetV2',
            depth=39,
            stem_channels=(8, 8, 16),
            stage_conv_channels=(8, 8, 8, 8),
            stage_out_channels=(16, 16, 24, 32),
            layers_per_block=2,
        ),
        neck=dict(type='LaGSFPN', in_channels=[24, 32], out_channels=16, num_outs=1),
        view_transformer=dict(
            type='LSSViewTransformer',
            in_channels=16,
            depth_head=dict(
                type='CameraAwareDepthNet',
                mid_channels=16,
                context_channels=8,
                num_blocks=1,
                aspp_kernel_sizes=(1, 3),
                aspp_dilations=(1, 2),
            ),
            grid=dict(range=PAPER_RANGE, voxel_size=(0.8, 0.8, 0.8)),
        ),
        voxel_backbone=dict(type='VoxelFPN', in_channels=8, channels=(4, 8, 8)),
    )
    pyramid, volume, depth = model(imgs, **geometry)
    assert [tuple(v.shape) for v in pyramid] == [(1, 4, 100, 100, 8), (1, 8, 50, 50, 4), (1, 8, 25, 25, 2)]
    assert depth.shape == (1, 6, 92, 4, 10) and float(volume.detach().abs().sum()) > 0

    stem = model.backbone.stem[0].weight
    head = model.view_transformer.depth_head
    first_voxel_conv = model.voxel_backbone.stages[0][0].conv1.conv.weight

    # 1) A loss on the voxel pyramid alone reaches all three, the depth head through both D and F.
    sum(v.square().mean() for v in pyramid).backward(retain_graph=True)
    for name, p in [
        ('backbone stem', stem),
        ('depth head D', head.depth_conv.weight),
        ('depth head F', head.context_conv.weight),
        ('voxel backbone', first_voxel_conv),
    ]:
        assert p.grad is not None and float(p.grad.abs().sum()) > 0, name
    model.zero_grad(set_to_none=True)

    # 2) The LiDAR depth loss reaches D and the image backbone, not F or the voxel backbone.
    loss = model.view_transformer.loss(depth, batch_samples(gt_depth=gt_depth))['loss_depth']
    assert torch.isfinite(loss) and float(loss.detach()) > 0
    loss.backward()
    assert float(head.depth_conv.weight.grad.abs().sum()) > 0 and float(stem.grad.abs().sum()) > 0
    assert head.context_conv.weight.grad is None and first_voxel_conv.grad is None


@pytest.mark.full_size
def test_paper_config_on_six_real_images_320x800(nuscenes_demo_dir):
    """VoVNetV2-99 + LaGSFPN + camera-aware depth net + LSS (92 bins, 256 ch, 200x200x16) + VoxelFPN
    on the real 320x800 views."""
    torch.manual_seed(0)
    imgs, geometry, gt_depth = _real_inputs(nuscenes_demo_dir, 0.5, 130, (320, 800))
    model = FrontEnd(
        backbone=dict(type='VoVNetV2', depth=99, out_indices=(2, 3)),
        neck=dict(type='LaGSFPN', in_channels=[768, 1024], out_channels=256, num_outs=1),
        view_transformer=dict(type='LSSViewTransformer', grid=dict(range=PAPER_RANGE, voxel_size=(0.4,) * 3)),
        voxel_backbone=dict(type='VoxelFPN'),
    ).eval()
    with torch.no_grad():
        pyramid, volume, depth = model(imgs, **geometry)
        loss = model.view_transformer.loss(depth, batch_samples(gt_depth=gt_depth))['loss_depth']
    assert depth.shape == (1, 6, 92, 20, 50)
    assert volume.shape == (1, 256, 200, 200, 16)
    assert [tuple(v.shape) for v in pyramid] == [
        (1, 32, 200, 200, 16),
        (1, 64, 100, 100, 8),
        (1, 96, 50, 50, 4),
    ]
    # The six cameras see all around: lifted features reach every quadrant of the grid.
    occupied = volume.abs().sum(dim=(0, 1, 4)) > 0  # (X, Y)
    for quadrant in (occupied[:100, :100], occupied[:100, 100:], occupied[100:, :100], occupied[100:, 100:]):
        assert bool(quadrant.any())
    assert torch.isfinite(loss) and float(loss) > 0
