"""Lifting geometry on the real nuScenes demo calibration, against a hand back-projection.

The release's conventions: a feature cell's ray passes through the top-left corner ``(16 c, 16 r)``
of its pixel block, bin ``k``'s point sits at the bin start ``1 + 44 k / 92``, the frustum is float32
and the voxel index truncates toward zero.
"""

import os

import numpy as np
import pytest
import torch

from lags.models.view_transformers import LSSViewTransformer
from lags.structures import GridSpec

from ._demo import ORIG_HW, aug_matrix, back_project, load_demo

GRID_MIN = np.array([-40.0, -40.0, -1.0])
VOXEL = 0.4
GRID_SHAPE = np.array([200, 200, 16])
STRIDE = 16
BIN_STARTS = 1.0 + np.arange(92) * 44.0 / 92  # uniform 92 bins over [1, 45] m: their starts, by hand
#: float32 frustum (the release's): metres of error allowed against the float64 hand points (<= 61 m).
ATOL_F32 = 3e-5
PAPER_GRID = GridSpec((-40.0, -40.0, -1.0, 40.0, 40.0, 5.4), (VOXEL,) * 3)
#: A tiny released depth head: only the geometry is tested here.
HEAD = dict(type='CameraAwareDepthNet', mid_channels=4, context_channels=4, num_blocks=0, with_aspp=False)


@pytest.fixture(scope='module')
def vt() -> LSSViewTransformer:
    return LSSViewTransformer(grid=PAPER_GRID, in_channels=4, depth_head=HEAD, with_loss=False)


@pytest.fixture(scope='module')
def demo():
    from tests.conftest import NUSCENES_DEMO

    if not os.path.isdir(NUSCENES_DEMO):
        pytest.skip(f'shared fixture folder {NUSCENES_DEMO} is absent (a user clone has no ../shared)')
    return load_demo(NUSCENES_DEMO)


@pytest.fixture(scope='module')
def plain(vt, demo):
    """Geometry and pooling plan of the un-augmented 900x1600 views (56x100 cells), built once."""
    feat_hw = (ORIG_HW[0] // STRIDE, ORIG_HW[1] // STRIDE)
    geo = _tensors(demo)
    return feat_hw, vt.get_geometry(feat_hw, **geo), vt.build_plan(feat_hw, **geo)


def _voxel_of(p: np.ndarray) -> tuple[np.ndarray, bool]:
    """Hand voxel index of a point (truncation toward zero), and whether it is inside and clear of
    voxel faces."""
    rel = (p - GRID_MIN) / VOXEL
    idx = np.trunc(rel).astype(int)
    frac = rel - np.floor(rel)
    ok = bool(((idx >= 0) & (idx < GRID_SHAPE)).all() and ((frac > 1e-3) & (frac < 1 - 1e-3)).all())
    return idx, ok


def _probe_volume(vt, plan, probes, depth_shape):
    """One-channel volume: a unit feature at each probe's cell with all its depth mass in one bin."""
    depth = torch.zeros(depth_shape)
    context = torch.zeros(depth_shape[0], depth_shape[1], 1, *depth_shape[3:])
    for n, r, c, k in probes:
        depth[0, n, k, r, c] = 1.0
        context[0, n, 0, r, c] = 1.0
    return vt.lift(depth, context, plan)


def _assert_mass_at(volume, voxels):
    """The volume holds exactly one unit of mass per expected voxel, nothing elsewhere."""
    expected = {}
    for vox in voxels:
        expected[tuple(int(i) for i in vox)] = expected.get(tuple(int(i) for i in vox), 0) + 1
    nz = volume[0, 0].nonzero()
    got = {tuple(i): float(volume[0, 0][tuple(i)]) for i in nz.tolist()}
    assert set(got) == set(expected), f'mass at {sorted(got)}, expected {sorted(expected)}'
    for vox, count in expected.items():
        assert got[vox] == pytest.approx(count, abs=1e-6)


def _pick_probes(cams, feat_hw, pixel_of_cell, calib, rng, per_cam=4):
    """Random (n, r, c, k) whose hand point is inside the grid and clear of voxel faces."""
    probes, points, voxels = [], [], []
    used = set()
    for n in cams:
        found = 0
        for _ in range(5000):
            r, c, k = rng.integers(feat_hw[0]), rng.integers(feat_hw[1]), rng.integers(92)
            if (n, r, c) in used:
                continue
            u, v = pixel_of_cell(r, c)
            p = back_project(u, v, BIN_STARTS[k], calib['cam2img'][n], np.linalg.inv(calib['lidar2cam'][n]))
            vox, ok = _voxel_of(p)
            if ok:
                used.add((n, r, c))
                probes.append((n, int(r), int(c), int(k)))
                points.append(p)
                voxels.append(vox)
                found += 1
                if found == per_cam:
                    break
        assert found == per_cam, f'camera {n}: no probe inside the grid'
    return probes, np.array(points), voxels


def _tensors(calib, aug=None):
    out = dict(
        cam2img=torch.from_numpy(calib['cam2img'])[None],
        lidar2cam=torch.from_numpy(calib['lidar2cam'])[None],
    )
    if aug is not None:
        out['img_aug_matrix'] = torch.from_numpy(np.broadcast_to(aug, (6, 4, 4)).copy())[None]
    return out


def test_probe_lands_in_hand_back_projected_voxel(vt, demo, plain):
    """No augmentation: cell (r, c)'s ray passes through pixel (16 c, 16 r) of the 900x1600 image."""
    feat_hw, pts, plan = plain
    rng = np.random.default_rng(0)
    probes, points, voxels = _pick_probes(range(6), feat_hw, lambda r, c: (c * STRIDE, r * STRIDE), demo, rng)
    assert pts.shape == (1, 6, 92, *feat_hw, 3) and pts.dtype == torch.float32
    for (n, r, c, k), p in zip(probes, points):
        np.testing.assert_allclose(pts[0, n, k, r, c].double().numpy(), p, atol=ATOL_F32)
    volume = _probe_volume(vt, plan, probes, (1, 6, 92, *feat_hw))
    assert volume.shape == (1, 1, 200, 200, 16)
    _assert_mass_at(volume, voxels)


@pytest.mark.parametrize('flip', [False, True])
def test_resize_crop_flip_hits_the_same_point(vt, demo, flip):
    """The 320x800 training view: resize 0.5, crop 130 rows off the top, optionally flip."""
    scale, crop, out_hw = 0.5, (0.0, 130.0), (320, 800)
    feat_hw = (out_hw[0] // STRIDE, out_hw[1] // STRIDE)
    aug = aug_matrix(scale, crop, flip_width=out_hw[1] if flip else None)

    def pixel_of_cell(r, c):  # invert the augmentation by hand
        u_aug, v_aug = c * STRIDE, r * STRIDE
        u_crop = out_hw[1] - u_aug if flip else u_aug
        return (u_crop + crop[0]) / scale, (v_aug + crop[1]) / scale

    rng = np.random.default_rng(1)
    probes, points, voxels = _pick_probes(range(6), feat_hw, pixel_of_cell, demo, rng)
    pts = vt.get_geometry(feat_hw, **_tensors(demo, aug))
    for (n, r, c, k), p in zip(probes, points):
        np.testing.assert_allclose(pts[0, n, k, r, c].double().numpy(), p, atol=ATOL_F32)
    volume = _probe_volume(vt, vt.build_plan(feat_hw, **_tensors(demo, aug)), probes, (1, 6, 92, *feat_hw))
    _assert_mass_at(volume, voxels)
    if flip:
        # Corner rays: a flipped image's column w-1-c passes through u = W - 16 (w-1-c) = 16 (c+1),
        # the ray of the unflipped image's column c+1.
        plain = vt.get_geometry(feat_hw, **_tensors(demo, aug_matrix(scale, crop)))
        torch.testing.assert_close(pts.flip(-2)[..., :-1, :], plain[..., 1:, :], atol=ATOL_F32, rtol=0)


def test_upscale_crop_flip_matches_unaugmented_cell(vt, demo):
    """Resize x3 + crop + flip: cell (3r - y0/16, W'/16 + x0/16 - 3c) of the augmented image has
    the same corner pixel as cell (r, c) of the original (u' = W' - (3 u - x0), v' = 3 v - y0), so
    the same 3D points."""
    n, (r, c) = 0, (30, 57)
    scale, out_hw = 3.0, (320, 800)
    x0 = STRIDE * ((48 * c - 400) // STRIDE)
    y0 = STRIDE * ((48 * r - 160) // STRIDE)
    r_aug = 3 * r - y0 // STRIDE
    c_aug = out_hw[1] // STRIDE + x0 // STRIDE - 3 * c
    feat_aug = (out_hw[0] // STRIDE, out_hw[1] // STRIDE)
    assert 0 <= r_aug < feat_aug[0] and 0 <= c_aug < feat_aug[1]
    calib = {k: v[n : n + 1] for k, v in demo.items() if k in ('cam2img', 'lidar2cam')}
    geo = dict(
        cam2img=torch.from_numpy(calib['cam2img'])[None],
        lidar2cam=torch.from_numpy(calib['lidar2cam'])[None],
    )
    aug = torch.from_numpy(aug_matrix(scale, (x0, y0), flip_width=out_hw[1]))[None, None]
    pts_aug = vt.get_geometry(feat_aug, img_aug_matrix=aug, **geo)[0, 0, :, r_aug, c_aug]
    pts_orig = vt.get_geometry((ORIG_HW[0] // STRIDE, ORIG_HW[1] // STRIDE), **geo)[0, 0, :, r, c]
    torch.testing.assert_close(pts_aug, pts_orig, atol=ATOL_F32, rtol=0)
    hand = [
        back_project(c * 16, r * 16, d, calib['cam2img'][0], np.linalg.inv(calib['lidar2cam'][0]))
        for d in BIN_STARTS
    ]
    np.testing.assert_allclose(pts_aug.double().numpy(), np.array(hand), atol=ATOL_F32)


def test_points_outside_grid_are_dropped_not_clamped(vt, demo, plain):
    feat_hw, _, plan = plain
    r, c, k = 28, 50, 91  # front camera, image centre, farthest bin: ~45 m ahead (LiDAR y)
    p = back_project(
        c * 16,
        r * 16,
        BIN_STARTS[k],
        demo['cam2img'][0],
        np.linalg.inv(demo['lidar2cam'][0]),
    )
    assert np.abs(p[:2]).max() > 40.0
    volume = _probe_volume(vt, plan, [(0, r, c, k)], (1, 6, 92, *feat_hw))
    assert float(volume.abs().sum()) == 0.0
    flat = ((0 * 92 + k) * feat_hw[0] + r) * feat_hw[1] + c
    assert not bool((plan.point_index == flat).any())
    assert 0 < plan.num_points < 6 * 92 * feat_hw[0] * feat_hw[1]


def test_ego_frame_and_frame_augmentation(demo):
    vt_ego = LSSViewTransformer(grid=PAPER_GRID, in_channels=4, depth_head=HEAD, with_loss=False, frame='ego')
    vt_lidar = LSSViewTransformer(grid=PAPER_GRID, in_channels=4, depth_head=HEAD, with_loss=False)
    feat_hw = (4, 6)
    cam2img = torch.from_numpy(demo['cam2img'])[None]
    pts_ego = vt_ego.get_geometry(feat_hw, cam2img=cam2img, cam2ego=torch.from_numpy(demo['cam2ego'])[None])
    pts_lidar = vt_lidar.get_geometry(
        feat_hw, cam2img=cam2img, lidar2cam=torch.from_numpy(demo['lidar2cam'])[None]
    )
    # Ego frame: the hand back-projection with cam2ego. (lidar2ego @ lidar points differs by up
    # to ~0.4 m: the info's lidar2cam includes the ego motion between the LiDAR and camera
    # timestamps, so the two frames are not related by lidar2ego alone.)
    for n, r, c, k in [(0, 1, 2, 0), (3, 3, 5, 91), (5, 0, 0, 40)]:
        hand = back_project(c * STRIDE, r * STRIDE, BIN_STARTS[k], demo['cam2img'][n], demo['cam2ego'][n])
        np.testing.assert_allclose(pts_ego[0, n, k, r, c].double().numpy(), hand, atol=ATOL_F32)
        hand = back_project(
            c * STRIDE, r * STRIDE, BIN_STARTS[k], demo['cam2img'][n], np.linalg.inv(demo['lidar2cam'][n])
        )
        np.testing.assert_allclose(pts_lidar[0, n, k, r, c].double().numpy(), hand, atol=ATOL_F32)
    # A BEV augmentation (90 deg yaw + shift) moves every point by exactly that transform.
    yaw = torch.tensor([[0.0, -1, 0, 1.5], [1, 0, 0, -2], [0, 0, 1, 0.25], [0, 0, 0, 1]], dtype=torch.float64)
    pts_aug = vt_lidar.get_geometry(
        feat_hw,
        cam2img=cam2img,
        lidar2cam=torch.from_numpy(demo['lidar2cam'])[None],
        frame_aug_matrix=yaw[None],
    )
    expected = torch.stack([1.5 - pts_lidar[..., 1], pts_lidar[..., 0] - 2, pts_lidar[..., 2] + 0.25], -1)
    torch.testing.assert_close(pts_aug, expected, atol=ATOL_F32, rtol=0)


def test_bad_geometry_inputs_raise(vt, demo):
    feat_hw = (2, 3)
    geo = _tensors(demo)
    with pytest.raises(ValueError, match='lidar2cam'):
        vt.get_geometry(feat_hw, cam2img=geo['cam2img'])
    with pytest.raises(ValueError, match='cam2img'):
        vt.get_geometry(feat_hw, cam2img=geo['cam2img'][:, :3], lidar2cam=geo['lidar2cam'])
    with pytest.raises(ValueError, match='img_aug_matrix'):
        vt.get_geometry(feat_hw, img_aug_matrix=torch.eye(4)[None], **geo)


@pytest.mark.parametrize('frame', ['lidar', 'ego'])
def test_grid_frame_writes_the_lifting_and_camera_vector_matrices(demo, frame):
    """``LaGSGridFrame``: ``img2grid = inv(grid2img)`` (float64) lifts like the composed geometry;
    ``cam2grid`` is the static calibration (``cam2ego``, through ``lidar2ego`` for a LiDAR grid), which
    differs from the lifting's camera pose by the ego motion between the two timestamps."""
    from lags.datasets.transforms import LaGSGridFrame

    aug = aug_matrix(0.5, (0.0, 130.0))
    k4 = np.tile(np.eye(4), (6, 1, 1))
    k4[:, :3, :3] = demo['cam2img']
    results = dict(
        lidar2cam=demo['lidar2cam'],
        lidar2img=aug @ k4 @ demo['lidar2cam'],
        lidar2ego=demo['lidar2ego'],
        cam2ego=demo['cam2ego'],
    )
    out = LaGSGridFrame(frame).transform(dict(results))
    np.testing.assert_allclose(out['img2grid'] @ out['grid2img'], np.tile(np.eye(4), (6, 1, 1)), atol=1e-9)
    lidar2grid = np.eye(4) if frame == 'lidar' else demo['lidar2ego']
    np.testing.assert_allclose(
        out['cam2grid'], lidar2grid @ np.linalg.inv(demo['lidar2ego']) @ demo['cam2ego']
    )
    # the lifting's camera pose: inv(grid2cam); ~0.4 m from the static one on this keyframe (ego motion)
    moved = np.abs(np.linalg.inv(out['grid2cam'])[:, :3, 3] - out['cam2grid'][:, :3, 3]).max()
    assert 0.1 < moved < 1.0
    feat_hw = (20, 50)
    vt = LSSViewTransformer(
        grid=PAPER_GRID,
        in_channels=4,
        depth_head=HEAD,
        with_loss=False,
    )
    ours = vt.get_geometry(feat_hw, img2grid=torch.from_numpy(out['img2grid'])[None])
    composed = vt.get_geometry(
        feat_hw,
        cam2img=torch.from_numpy(demo['cam2img'])[None],
        img_aug_matrix=torch.from_numpy(np.broadcast_to(aug, (6, 4, 4)).copy())[None],
        lidar2cam=torch.from_numpy(out['grid2cam'])[None],
    )
    torch.testing.assert_close(ours, composed, atol=ATOL_F32, rtol=0)
    # without cam2ego (hand-made results) the static calibration is derived through the LiDAR frame
    fallback = LaGSGridFrame(frame).transform({k: v for k, v in results.items() if k != 'cam2ego'})
    np.testing.assert_allclose(fallback['cam2grid'], np.linalg.inv(fallback['grid2cam']), atol=1e-12)
