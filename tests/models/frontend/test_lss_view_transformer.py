"""LSSViewTransformer: config wiring, forward shapes, mass conservation, plan reuse, autocast, the
release's lifting conventions and their options."""

import math

import pytest
import torch
from mmdet3d.registry import MODELS

import lags  # noqa: F401  (registration)
from lags.models.view_transformers import float32_grid_shape, image_to_frame
from lags.structures import GridSpec
from tests.models.samples import batch_samples

SMALL_GRID = GridSpec((-8.0, -8.0, -2.0, 8.0, 8.0, 2.0), (1.0, 1.0, 1.0))
PAPER_GRID = GridSpec((-40.0, -40.0, -1.0, 40.0, 40.0, 5.4), (0.4, 0.4, 0.4))
#: The released depth head at tiny widths (ASPP of two branches).
SMALL_HEAD = dict(
    type='CameraAwareDepthNet',
    mid_channels=8,
    context_channels=3,
    num_blocks=1,
    aspp_kernel_sizes=(1, 3),
    aspp_dilations=(1, 2),
)


def _pinhole_rig(bsz=1, ncam=2):
    """Cameras at the origin looking along +x / +y of the frame (camera z forward, y down); the
    corner rays of a 16x32 image at stride 4 (v = 0, 4, 8, 12) stay within +-1.8 m of z = 0 up to 6 m."""
    k = torch.tensor([[20.0, 0, 16], [0, 20, 6], [0, 0, 1]], dtype=torch.float64)
    cam2img = k.expand(bsz, ncam, 3, 3).clone()
    looks = []
    for n in range(ncam):
        yaw = n * math.pi / 2
        fwd = torch.tensor([math.cos(yaw), math.sin(yaw), 0.0])
        right = torch.tensor([math.sin(yaw), -math.cos(yaw), 0.0])
        down = torch.tensor([0.0, 0.0, -1.0])
        cam2frame = torch.eye(4, dtype=torch.float64)
        cam2frame[:3, :3] = torch.stack([right, down, fwd], dim=1).double()
        looks.append(torch.linalg.inv(cam2frame))
    lidar2cam = torch.stack(looks).expand(bsz, ncam, 4, 4).clone()
    return cam2img, lidar2cam


def _cameras(bsz=1, ncam=2):
    """The rig's forward inputs: cam2img, lidar2cam and the depth head's static calibration
    cam2grid (here the lifting's camera pose: a LiDAR grid frame without ego motion)."""
    cam2img, lidar2cam = _pinhole_rig(bsz, ncam)
    return dict(cam2img=cam2img, lidar2cam=lidar2cam, cam2grid=torch.linalg.inv(lidar2cam))


def _vt(**kwargs):
    cfg = dict(
        type='LSSViewTransformer',
        in_channels=6,
        depth_head=SMALL_HEAD,
        grid=SMALL_GRID,
        depth_min=1.0,
        depth_max=7.0,
        num_bins=6,
        downsample=4,
    )
    cfg.update(kwargs)
    return MODELS.build(cfg)


def test_forward_shapes_and_mass_conservation():
    torch.manual_seed(0)
    vt = _vt()
    cams = _cameras(bsz=2)
    cam2img, lidar2cam = cams['cam2img'], cams['lidar2cam']
    feats = torch.randn(2, 2, 6, 4, 8)  # a 16x32 image at stride 4
    volume, depth = vt(feats, **cams)
    assert volume.shape == (2, 3, 16, 16, 4) and depth.shape == (2, 2, 6, 4, 8)
    assert volume.dtype == torch.float32
    # Every pseudo point of this rig lies inside the 16x16x4 m grid: nothing is lost.
    plan = vt.build_plan((4, 8), cam2img=cam2img, lidar2cam=lidar2cam)
    assert plan.num_points == 2 * 2 * 6 * 4 * 8
    _, context = vt.depth_head(feats, vt.camera_params(cam2img, cam2grid=cams['cam2grid']).float())
    expected = torch.einsum('bndhw,bnchw->bc', depth, context)
    torch.testing.assert_close(volume.sum(dim=(2, 3, 4)), expected, atol=1e-4, rtol=1e-5)
    # Camera 0 looks along +x: all its mass is in x > 0; camera 1 along +y.
    only0 = vt.lift(depth * torch.tensor([1.0, 0.0]).view(1, 2, 1, 1, 1), context, plan).detach()
    assert float(only0[:, :, :8].abs().sum()) == 0.0 and float(only0[:, :, 8:].abs().sum()) > 0


def test_plan_reuse_and_grid_dropping():
    torch.manual_seed(1)
    vt = _vt(depth_max=13.0, num_bins=12)  # far bins leave the 16 x 16 x 4 m grid
    cams = _cameras()
    feats = torch.randn(1, 2, 6, 4, 8)
    vt.eval()
    plan = vt.build_plan((4, 8), cam2img=cams['cam2img'], lidar2cam=cams['lidar2cam'])
    assert 0 < plan.num_points < 2 * 12 * 4 * 8
    v1, _ = vt(feats, **cams)
    v2, _ = vt(feats, **cams, plan=plan)
    torch.testing.assert_close(v1, v2, atol=0, rtol=0)


def test_gradients_reach_depth_and_context_through_lifting():
    torch.manual_seed(2)
    vt = _vt()
    feats = torch.randn(1, 2, 6, 4, 8, requires_grad=True)
    volume, _ = vt(feats, **_cameras())
    (volume * torch.randn_like(volume)).sum().backward()
    assert feats.grad.abs().sum() > 0
    assert vt.depth_head.depth_conv.weight.grad.abs().sum() > 0
    assert vt.depth_head.context_conv.weight.grad.abs().sum() > 0


def test_bf16_autocast_keeps_geometry_and_float32_pooling():
    torch.manual_seed(3)
    vt = _vt().eval()
    cams = _cameras()
    cam2img, lidar2cam = cams['cam2img'], cams['lidar2cam']
    feats = torch.randn(1, 2, 6, 4, 8)
    ref_plan = vt.build_plan((4, 8), cam2img=cam2img, lidar2cam=lidar2cam)
    with torch.autocast('cpu', dtype=torch.bfloat16):
        plan = vt.build_plan((4, 8), cam2img=cam2img, lidar2cam=lidar2cam)
        volume, depth = vt(feats, **cams)
    assert torch.equal(plan.voxel_index, ref_plan.voxel_index)
    assert volume.dtype == torch.float32 and depth.dtype == torch.float32


def test_loss_wiring_uses_the_transformer_bins():
    vt = _vt()
    loss = vt.loss_depth
    assert loss.num_bins == 6 and loss.downsample == 4
    torch.testing.assert_close(loss.edges, torch.linspace(1.0, 7.0, 7, dtype=torch.float64))
    depth = torch.full((1, 2, 6, 4, 8), 1 / 6)
    gt = torch.zeros(1, 2, 16, 32)
    gt[0, 0, 0, 0] = 2.5
    out = vt.loss(depth, batch_samples(gt_depth=gt))
    assert set(out) == {'loss_depth'} and float(out['loss_depth']) > 0
    with pytest.raises(RuntimeError, match='with_loss=False'):
        _vt(with_loss=False).loss(depth, batch_samples(gt_depth=gt))


@pytest.mark.parametrize(
    'kwargs, match',
    [
        (dict(depth_head=dict(SMALL_HEAD, num_bins=5)), 'CameraAwareDepthNet: num_bins=5 .* conflicts'),
        (dict(loss_depth=dict(type='LaGSDepthLoss', depth_max=40.0)), 'LaGSDepthLoss: depth_max=40.0 .*'),
        (dict(grid=dict(range=SMALL_GRID.range, voxel_size=(0.3, 1.0, 1.0))), 'not a whole, positive number'),
        (dict(depth_min=0.0), 'depth_min'),
        (dict(frame='global'), 'frame'),
        (dict(pool_impl='bev_pool_v2'), 'pool_impl'),
        (dict(bin_mode='log'), 'unknown'),
    ],
)
def test_bad_config_raises(kwargs, match):
    with pytest.raises(ValueError, match=match):
        _vt(**kwargs)


def test_paper_defaults():
    vt = MODELS.build(dict(type='LSSViewTransformer', grid=PAPER_GRID.to_dict()))
    assert vt.grid == PAPER_GRID and vt.grid.shape == (200, 200, 16) == float32_grid_shape(vt.grid)
    assert vt.num_bins == 92 and vt.downsample == 16
    assert vt.out_channels == 256 and vt.frame == 'lidar'
    # the released depth head is the default
    assert type(vt.depth_head).__name__ == 'CameraAwareDepthNet' and vt.needs_camera_params
    assert vt.depth_head.num_bins == 92 and vt.depth_head.stem.conv.in_channels == 256
    assert vt.loss_depth.loss_weight == 1.0
    # The release's conventions: bin starts, corner rays, truncation.
    assert (vt.bin_anchor, vt.cell_anchor, vt.voxel_rounding) == ('start', 'corner', 'trunc')
    assert vt.bin_depths.dtype == torch.float32
    assert float(vt.bin_depths[0]) == 1.0 and float(vt.bin_depths[-1]) == pytest.approx(45.0 - 44.0 / 92)


def test_grid_size_is_counted_in_float32():
    """80 m / 0.4 m is 200 in float32 and 199.999997 -> 199 in float64 on the float32 values: the
    release counts in float32; a grid whose float32 count differs from GridSpec's is refused."""
    f32 = torch.tensor([80.0, 0.4], dtype=torch.float32).double()
    assert int(f32[0] / f32[1]) == 199 and float32_grid_shape(PAPER_GRID) == (200, 200, 16)
    odd = GridSpec((0.0, 0.0, 0.0, 1.3, 1.0, 1.0), (0.1, 0.5, 0.5))  # 1.3f / 0.1f = 12.999999
    assert odd.shape == (13, 2, 2) and float32_grid_shape(odd) == (12, 2, 2)
    with pytest.raises(ValueError, match='float32'):
        _vt(grid=odd.to_dict())


def test_release_conventions_and_their_options():
    """Corner rays and bin starts by default; the former pixel centres / bin centres / floor remain
    options, each moving the points as stated."""
    cam2img, lidar2cam = _pinhole_rig()
    geo = dict(cam2img=cam2img, lidar2cam=lidar2cam)
    pts = _vt().get_geometry((4, 8), **geo)
    assert pts.dtype == torch.float32
    # Camera 0 looks along +x (camera z): bin k at x = 1 + k exactly; u = 4 c -> lateral -(4 c - 16) / 20 x.
    torch.testing.assert_close(pts[0, 0, :, 0, 0, 0], torch.arange(6.0) + 1.0)
    torch.testing.assert_close(pts[0, 0, 0, 0, :, 1], -(torch.arange(8.0) * 4 - 16) / 20)
    centre_bins = _vt(bin_anchor='centre').get_geometry((4, 8), **geo)
    torch.testing.assert_close(centre_bins[0, 0, :, 0, 0, 0], torch.arange(6.0) + 1.5)
    centre_rays = _vt(cell_anchor='centre').get_geometry((4, 8), **geo)
    torch.testing.assert_close(centre_rays[0, 0, 0, 0, :, 1], -(torch.arange(8.0) * 4 + 2 - 16) / 20)
    # A point 0.3 voxel below the grid's lower x face: voxel 0 (trunc) or dropped (floor).
    grid = GridSpec((1.3, -8.0, -2.0, 9.3, 8.0, 2.0), (1.0, 1.0, 1.0))
    kept = {}
    for rounding in ('trunc', 'floor'):
        plan = _vt(grid=grid.to_dict(), voxel_rounding=rounding).build_plan((4, 8), **geo)
        cam0 = plan.point_index[plan.point_index < 6 * 4 * 8]  # camera 0 looks along +x
        kept[rounding] = set((cam0 // (4 * 8)).tolist())  # its bins with a point in the grid
    # camera 0's first bin (x = 1.0) is 0.3 voxel below x_min = 1.3: kept by trunc only
    assert kept['trunc'] == set(range(6)) and kept['floor'] == set(range(1, 6))
    for option, value in (('cell_anchor', 'middle'), ('bin_anchor', 'end'), ('voxel_rounding', 'round')):
        with pytest.raises(ValueError, match=option):
            _vt(**{option: value})


def test_img2grid_is_the_composed_matrix_rounded_once():
    """The pipeline's float64 img2grid and the fallback composition give the same float32 points;
    img2grid excludes a second extrinsic."""
    cam2img, lidar2cam = _pinhole_rig()
    aug = torch.eye(4, dtype=torch.float64).expand(1, 2, 4, 4).clone()
    aug[..., 0, 0] = aug[..., 1, 1] = 0.5
    aug[..., 1, 2] = -3.0  # resize by 1/2, crop 3 rows (depth-scaled form: column 2)
    vt = _vt()
    img2grid = image_to_frame(cam2img, torch.linalg.inv(lidar2cam), aug)
    k_aug = aug @ torch.nn.functional.pad(cam2img, (0, 1, 0, 1))
    k_aug[..., 3, 3] = 1.0
    torch.testing.assert_close(img2grid, torch.linalg.inv(k_aug @ lidar2cam), rtol=1e-12, atol=1e-12)
    a = vt.get_geometry((4, 8), img2grid=img2grid)
    b = vt.get_geometry((4, 8), cam2img=cam2img, img_aug_matrix=aug, lidar2cam=lidar2cam)
    assert torch.equal(a, b) and torch.equal(a, vt.get_geometry((4, 8), img2grid=img2grid.float()))
    with pytest.raises(ValueError, match='not both'):
        vt.get_geometry((4, 8), img2grid=img2grid, lidar2cam=lidar2cam)
    with pytest.raises(ValueError, match='img2grid must have shape'):
        vt.get_geometry((4, 8), img2grid=img2grid[..., :3, :])


def test_float64_inputs_pool_in_float64():
    cam2img, lidar2cam = _pinhole_rig()
    vt = _vt()
    plan = vt.build_plan((4, 8), cam2img=cam2img, lidar2cam=lidar2cam)
    depth = torch.rand(1, 2, 6, 4, 8, dtype=torch.float64)
    context = torch.randn(1, 2, 3, 4, 8, dtype=torch.float64)
    assert vt.lift(depth, context, plan).dtype == torch.float64
    assert vt.lift(depth.half(), context.bfloat16(), plan).dtype == torch.float32


def test_the_grid_defines_the_volume_and_is_required():
    half = GridSpec((0.0, -8.0, -2.0, 8.0, 8.0, 2.0), (1.0, 1.0, 1.0))  # only x >= 0
    vt = _vt(grid=half.to_dict())
    assert vt.grid == half
    cams = _cameras()
    cam2img, lidar2cam = cams['cam2img'], cams['lidar2cam']
    volume, _ = vt(torch.randn(1, 2, 6, 4, 8), **cams)
    assert volume.shape == (1, 3, 8, 16, 4)
    plan = vt.build_plan((4, 8), cam2img=cam2img, lidar2cam=lidar2cam)
    # Camera 0 looks along +x: all its 6 * 4 * 8 points are inside; camera 1 (+y) loses x < 0.
    cam = plan.point_index // (6 * 4 * 8)
    assert int((cam == 0).sum()) == 6 * 4 * 8 and 0 < int((cam == 1).sum()) < 6 * 4 * 8
    with pytest.raises(TypeError, match='grid'):
        MODELS.build(dict(type='LSSViewTransformer', in_channels=6, depth_head=SMALL_HEAD))


def test_missing_or_bad_camera_inputs_raise():
    vt = _vt()
    cams = _cameras()
    cam2img, lidar2cam, cam2grid = cams['cam2img'], cams['lidar2cam'], cams['cam2grid']
    feats = torch.randn(1, 2, 6, 4, 8)
    # the depth head's camera vector first, then the lifting's geometry
    with pytest.raises(ValueError, match='needs the camera vector: pass cam2img .* and cam2grid'):
        vt(feats, cam2img=cam2img, lidar2cam=lidar2cam)
    with pytest.raises(ValueError, match='needs the camera vector'):
        vt(feats)
    with pytest.raises(ValueError, match='needs img2grid or lidar2cam'):
        vt(feats, cam2img=cam2img, cam2grid=cam2grid)
    with pytest.raises(ValueError, match='needs img2grid or cam2ego'):
        _vt(frame='ego')(feats, **cams)
    with pytest.raises(ValueError, match='img_feats'):
        vt(feats[0], **cams)
    bad_aug = torch.eye(4).expand(1, 2, 4, 4).clone()
    bad_aug[..., 2, 2] = 2.0
    with pytest.raises(ValueError, match='keeps depth'):
        vt(feats, **cams, img_aug_matrix=bad_aug)


def test_3x3_and_4x4_augmentation_forms_agree():
    vt = _vt()
    cam2img, lidar2cam = _pinhole_rig()
    aff = torch.tensor([[-0.5, 0.0, 16.0], [0.0, 0.5, -2.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    full = torch.eye(4, dtype=torch.float64)
    full[:3, :3] = aff  # the depth-scaled form: a 3x3 is the 4x4's top-left block
    p3 = vt.get_geometry((4, 8), cam2img=cam2img, lidar2cam=lidar2cam, img_aug_matrix=aff.expand(1, 2, 3, 3))
    p4 = vt.get_geometry((4, 8), cam2img=cam2img, lidar2cam=lidar2cam, img_aug_matrix=full.expand(1, 2, 4, 4))
    plain = vt.get_geometry((4, 8), cam2img=cam2img, lidar2cam=lidar2cam)
    torch.testing.assert_close(p3, p4, atol=0, rtol=0)
    assert not torch.allclose(p3, plain)
