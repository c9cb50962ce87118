"""CameraAwareDepthNet and depth_camera_params: the camera vector, shapes, errors, LSS wiring."""

import pytest
import torch
from mmdet3d.registry import MODELS

import lags  # noqa: F401  (registration)
from lags.models.view_transformers import depth_camera_params
from lags.structures import GridSpec

from .test_lss_view_transformer import _pinhole_rig

SMALL = dict(
    type='CameraAwareDepthNet',
    in_channels=6,
    mid_channels=8,
    context_channels=3,
    num_bins=5,
    num_blocks=1,
    aspp_dilations=(1, 2),
    aspp_kernel_sizes=(1, 3),
)


def test_camera_vector_layout():
    k = torch.tensor([[100.0, 0.5, 40.0], [0.0, 90.0, 30.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    cam2frame = torch.arange(16, dtype=torch.float64).view(4, 4)
    aug = torch.eye(4, dtype=torch.float64)
    aug[0, 0] = aug[1, 1] = 0.5
    aug[1, 2] = -10.0  # resize by 1/2, then crop 10 rows off the top (depth-scaled: column 2)
    vec = depth_camera_params(k.expand(1, 2, 3, 3), cam2frame.expand(1, 2, 4, 4), aug.expand(1, 2, 4, 4))
    assert vec.shape == (1, 2, 17) and vec.dtype == torch.float64
    expected = torch.tensor(
        [50.0, 45.0, 20.0, 5.0, 0.25, *cam2frame[:3].flatten().tolist()], dtype=torch.float64
    )
    torch.testing.assert_close(vec[0, 1], expected)
    # The 3x3 form is the 4x4's top-left block, as in lss_geometry.
    aug3 = aug[:3, :3]
    torch.testing.assert_close(
        depth_camera_params(k.expand(1, 2, 3, 3), cam2frame.expand(1, 2, 4, 4), aug3.expand(1, 2, 3, 3)), vec
    )
    # mmdet3d's ImageAug3D form (translation in column 3) would silently drop the crop: refused.
    mmdet3d_form = torch.eye(4, dtype=torch.float64)
    mmdet3d_form[0, 0] = mmdet3d_form[1, 1] = 0.5
    mmdet3d_form[1, 3] = -10.0
    with pytest.raises(ValueError, match='column 2'):
        depth_camera_params(
            k.expand(1, 2, 3, 3), cam2frame.expand(1, 2, 4, 4), mmdet3d_form.expand(1, 2, 4, 4)
        )


def test_camera_vector_shape_errors():
    with pytest.raises(ValueError, match='cam2frame'):
        depth_camera_params(torch.eye(3).expand(2, 3, 3), torch.eye(4).expand(2, 4, 4))
    with pytest.raises(ValueError, match='cam2img'):
        depth_camera_params(torch.eye(2).expand(1, 2, 2, 2), torch.eye(4).expand(1, 2, 4, 4))
    with pytest.raises(ValueError, match='img_aug_matrix'):
        depth_camera_params(torch.eye(3).expand(1, 2, 3, 3), torch.eye(4).expand(1, 2, 4, 4), torch.eye(4))


def test_shapes_softmax_and_errors():
    head = MODELS.build(SMALL).eval()
    feats = torch.randn(2, 3, 6, 4, 5)
    camera = torch.randn(2, 3, 17)
    depth, context = head(feats, camera)
    assert depth.shape == (2, 3, 5, 4, 5) and context.shape == (2, 3, 3, 4, 5)
    assert depth.dtype == torch.float32
    torch.testing.assert_close(depth.sum(2), torch.ones(2, 3, 4, 5))
    # The camera vector matters, per camera.
    camera2 = camera.clone()
    camera2[:, 1] += 1.0
    depth2, _ = head(feats, camera2)
    torch.testing.assert_close(depth[:, 0], depth2[:, 0])
    assert not torch.allclose(depth[:, 1], depth2[:, 1])
    with pytest.raises(ValueError, match=r'camera_params of shape \(2, 3, 17\), got None'):
        head(feats)
    with pytest.raises(ValueError, match=r'got \(2, 3, 12\)'):
        head(feats, camera[..., :12])
    with pytest.raises(ValueError, match=r'\(B, N, C, h, w\)'):
        head(feats[0], camera[0])
    with pytest.raises(ValueError, match='num_bins'):
        MODELS.build(dict(SMALL, num_bins=0))
    with pytest.raises(ValueError, match='kernel sizes'):
        MODELS.build(dict(SMALL, aspp_kernel_sizes=(1,)))


def test_released_defaults():
    head = MODELS.build(dict(type='CameraAwareDepthNet', in_channels=256, num_bins=92))  # the paper's
    assert head.needs_camera_params and head.num_bins == 92 and head.context_channels == 256
    assert sum(p.numel() for p in head.parameters()) == 6_857_342
    assert len(head.depth_blocks) == 3 and len(head.aspp.branches) == 4
    no_aspp = MODELS.build(dict(SMALL, with_aspp=False))
    assert isinstance(no_aspp.aspp, torch.nn.Identity)


def test_view_transformer_passes_the_camera_vector():
    """LSSViewTransformer builds the vector from cam2img, img_aug_matrix and cam2grid (the static
    calibrated camera -> grid frame), not from the lifting's extrinsic (row 6 of the test path)."""
    torch.manual_seed(0)
    vt = MODELS.build(
        dict(
            type='LSSViewTransformer',
            in_channels=6,
            depth_head=SMALL,
            grid=GridSpec((-8.0, -8.0, -2.0, 8.0, 8.0, 2.0), (1.0, 1.0, 1.0)),
            depth_min=1.0,
            depth_max=6.0,
            num_bins=5,
            downsample=4,
            with_loss=False,
        )
    ).eval()
    cam2img, lidar2cam = _pinhole_rig(bsz=1)
    aug = torch.eye(4, dtype=torch.float64).expand(1, 2, 4, 4).clone()
    aug[..., 0, 2] = -2.0
    # The static calibration differs from the lifting's extrinsic (ego motion between timestamps).
    cam2grid = torch.linalg.inv(lidar2cam).clone()
    cam2grid[..., 0, 3] += 0.3
    feats = torch.randn(1, 2, 6, 4, 8)
    volume, depth = vt(feats, cam2img=cam2img, img_aug_matrix=aug, lidar2cam=lidar2cam, cam2grid=cam2grid)
    assert volume.shape == (1, 3, 16, 16, 4) and depth.shape == (1, 2, 5, 4, 8)
    camera = depth_camera_params(cam2img, cam2grid, aug)
    torch.testing.assert_close(vt.camera_params(cam2img, aug, cam2grid), camera)
    expected, _ = vt.depth_head(feats, camera.float())
    torch.testing.assert_close(depth, expected)
    lidar_timestamp, _ = vt.depth_head(
        feats, depth_camera_params(cam2img, torch.linalg.inv(lidar2cam), aug).float()
    )
    assert not torch.allclose(depth, lidar_timestamp)
    with pytest.raises(ValueError, match='cam2grid'):
        vt(feats, cam2img=cam2img, img_aug_matrix=aug, lidar2cam=lidar2cam)
