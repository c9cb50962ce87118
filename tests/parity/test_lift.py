"""Parity of the LSS lifting (``LSSViewTransformer`` geometry, plan and pooling, and the data's
``img2grid``) with the release's ``LiftAndPool`` / ``bev_pool_v2`` fixture (``lift``).

Everything comes from the sidecar and the npz: grid, bins, image / feature sizes, the cameras'
matrices, the depth probabilities and context, and the stored outputs. Our volume is
``(B, C, X, Y, Z)``, the release's ``(B, C, Z, Y, X)`` (voxel rank ``z ny nx + y nx + x``).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from mmdet3d.registry import MODELS

import lags  # noqa: F401  (registration)
from lags.datasets.transforms import LaGSGridFrame
from lags.models.view_transformers import float32_grid_shape, voxel_coords
from tests.parity.official import Fixture

STAGE = 'lift'
#: The release's depth scaling name -> our bin layout.
BIN_MODES = {'linear': 'uniform'}
#: (rtol, atol_scale) of the volume per dtype (FIXTURES.md: rtol 1e-10 in float64, 1e-6 in float32;
#: the atol scale covers voxels whose sum cancels to ~0).
TOLERANCES = {torch.float64: (1e-10, 1e-12), torch.float32: (1e-6, 1e-6)}
DTYPES = pytest.mark.parametrize('dtype', [torch.float64, torch.float32], ids=['fp64', 'fp32'])
#: float32 geometry: |ours - release float32| in ulps of the coordinate's magnitude (the matmul's
#: sum order is free; FIXTURES.md: all float32 variants agree on every voxel).
GEOMETRY_ULPS = 4


@pytest.fixture(scope='module')
def fixture() -> Fixture:
    return Fixture(STAGE)


def _vt(fixture: Fixture, **options):
    cfg = fixture.sidecar['config']
    (img_h, img_w), (feat_h, feat_w) = cfg['image_hw'], cfg['feature_hw']
    stride = img_w // feat_w
    assert stride * feat_w == img_w and stride * feat_h == img_h, 'the fixture image is not stride x features'
    vmin, vmax = cfg['voxel_range'][:3], cfg['voxel_range'][3:]
    return MODELS.build(
        dict(
            type='LSSViewTransformer',
            grid=dict(range=(*vmin, *vmax), voxel_size=tuple(cfg['voxel_size']), frame='ego'),
            in_channels=4,
            # the released depth head at a tiny width: only the lifting is compared here
            depth_head=dict(
                type='CameraAwareDepthNet',
                mid_channels=4,
                context_channels=cfg['context_channels'],
                num_blocks=0,
                with_aspp=False,
            ),
            depth_min=cfg['depth_range'][0],
            depth_max=cfg['depth_range'][1],
            num_bins=cfg['depth_bins'],
            bin_mode=BIN_MODES[cfg['depth_scaling']],
            downsample=stride,
            with_loss=False,
            **options,
        )
    )


def _img2grid(fixture: Fixture, dtype: torch.dtype) -> torch.Tensor:
    """What the release feeds: the float32 matrix, or (fp64) the float64 one the model rounds itself."""
    if dtype == torch.float32:
        return fixture.input('image_to_ego_4x4', torch.float32)
    return fixture.input('image_to_ego_4x4_float64', torch.float64)


def _feat_hw(fixture: Fixture) -> tuple[int, int]:
    return tuple(int(v) for v in fixture.sidecar['config']['feature_hw'])


def _ranks(coords: torch.Tensor, inside: torch.Tensor, shape: tuple[int, int, int]) -> torch.Tensor:
    """The release's voxel rank ``z ny nx + y nx + x`` of each point, -1 where dropped."""
    nx, ny, _ = shape
    rank = (coords[..., 2] * ny + coords[..., 1]) * nx + coords[..., 0]
    return torch.where(inside, rank, torch.full_like(rank, -1))


def _point_ranks(vt, fixture: Fixture, dtype: torch.dtype, **geometry) -> tuple[torch.Tensor, torch.Tensor]:
    points = vt.get_geometry(_feat_hw(fixture), img2grid=_img2grid(fixture, dtype), **geometry)
    coords, inside = voxel_coords(
        points.reshape(-1, 3), vt.grid.min, vt.grid.voxel_size, vt.grid.shape, vt.voxel_rounding
    )
    return points.reshape(-1, 3), _ranks(coords, inside, vt.grid.shape)


def _expected_ranks(fixture: Fixture, ours: torch.Tensor) -> torch.Tensor:
    """The stored ranks, where a fragile point (within 1e-4 voxel of a face) may take either of its
    two listed ranks (float32 or float64 geometry: the release's GPU matmul may land either way)."""
    expected = torch.from_numpy(fixture.npz['output:point_rank'].astype(np.int64))
    idx = torch.from_numpy(fixture.npz['output:fragile_point_index'].astype(np.int64))
    alt = torch.from_numpy(fixture.npz['output:fragile_point_rank_float64'].astype(np.int64))
    take_alt = ours[idx] == alt
    expected[idx[take_alt]] = alt[take_alt]
    return expected


def test_grid_size_bins_and_pixel_rays_are_the_releases(fixture):
    """float32 grid size, bin starts (not centres) and top-left-corner rays (no +0.5)."""
    vt = _vt(fixture)
    grid = tuple(int(v) for v in fixture.npz['output:grid_size_xyz'])
    assert (
        float32_grid_shape(vt.grid) == vt.grid.shape == grid == tuple(fixture.sidecar['config']['grid_xyz'])
    )
    assert vt.bin_depths.dtype == torch.float32
    assert torch.equal(vt.bin_depths.double(), torch.from_numpy(fixture.npz['output:depth_bins_float32']))
    # The pixel of every feature cell's ray: one camera, bin depth 1 (the first bin starts at
    # depth_min; [u d, v d, d] / d), identity matrix.
    feat_h, feat_w = _feat_hw(fixture)
    pts = _vt(fixture).get_geometry((feat_h, feat_w), img2grid=torch.eye(4).expand(1, 1, 4, 4))[0, 0, 0]
    d0 = float(vt.bin_depths[0])
    u = torch.from_numpy(fixture.npz['output:pixel_u'])
    v = torch.from_numpy(fixture.npz['output:pixel_v'])
    torch.testing.assert_close(pts[0, :, 0].double() / d0, u, rtol=0, atol=0)
    torch.testing.assert_close(pts[:, 0, 1].double() / d0, v, rtol=0, atol=0)
    # The former pixel-centre rays (an option now) are half a cell off.
    centre = _vt(fixture, cell_anchor='centre').get_geometry(
        (feat_h, feat_w), img2grid=torch.eye(4)[None, None]
    )
    torch.testing.assert_close(
        centre[0, 0, 0, 0, :, 0].double() / d0 - u, torch.full_like(u, vt.downsample / 2)
    )
    # The former bin centres (an option now) are half a bin deeper.
    centres = _vt(fixture, bin_anchor='centre').bin_depths.double()
    assert not torch.equal(centres, torch.from_numpy(fixture.npz['output:depth_bins_float32']))


@DTYPES
def test_voxel_rank_of_every_frustum_point(fixture, dtype):
    vt = _vt(fixture)
    points, ours = _point_ranks(vt, fixture, dtype)
    assert points.dtype == torch.float32  # the release's geometry, whatever the input dtype
    expected = _expected_ranks(fixture, ours)
    bad = (ours != expected).nonzero().flatten()
    assert bad.numel() == 0, f'{bad.numel()} frustum points in another voxel, e.g. {bad[:8].tolist()}'
    checks = fixture.sidecar['checks']
    assert ours.numel() == checks['points_total']
    assert int((ours >= 0).sum()) == checks['points_kept'] == int((expected >= 0).sum())


def test_truncation_toward_zero_keeps_points_below_the_grid(fixture):
    """trunc keeps the points in (-1, 0) voxel units; floor (the former rule) drops them."""
    checks = fixture.sidecar['checks']
    vt = _vt(fixture)
    points, ranks = _point_ranks(vt, fixture, torch.float32)
    rel = (points - vt.grid.min_tensor()) / vt.grid.voxel_size_tensor()
    kept = ranks >= 0
    below = (rel < 0) & kept[:, None]
    assert below.sum(dim=0).tolist() == checks['points_kept_by_trunc_per_axis']
    assert int(below.any(dim=1).sum()) == checks['points_kept_by_truncation_toward_zero']
    _, floor_ranks = _point_ranks(_vt(fixture, voxel_rounding='floor'), fixture, torch.float32)
    assert int((floor_ranks >= 0).sum()) == checks['points_kept_if_floor_instead']
    assert int((floor_ranks >= 0).sum()) < checks['points_kept']


@DTYPES
def test_probe_points(fixture, dtype):
    npz = fixture.npz
    vt = _vt(fixture)
    points, ranks = _point_ranks(vt, fixture, dtype)
    cam_d_v_u = torch.from_numpy(npz['output:probe_cam_d_v_u'].astype(np.int64))
    index = torch.from_numpy(npz['output:probe_point_index'].astype(np.int64))
    nbin, (feat_h, feat_w) = vt.num_bins, _feat_hw(fixture)
    cam, d, v, u = cam_d_v_u.unbind(1)
    assert torch.equal(((cam * nbin + d) * feat_h + v) * feat_w + u, index)  # (cam, d, v, u) order
    ours = points[index].double()
    ref32 = torch.from_numpy(npz['output:probe_xyz_ego_float32'])
    ulp = torch.finfo(torch.float32).eps * ref32.abs().clamp_min(1.0)
    assert bool(((ours - ref32).abs() <= GEOMETRY_ULPS * ulp).all()), (ours - ref32).abs().max()
    # The float64 geometry, to float32 accuracy (the frustum in float32, |xyz| <= ~60 m).
    ref64 = torch.from_numpy(npz['output:probe_xyz_ego'])
    assert bool(((ours - ref64).abs() <= 8 * GEOMETRY_ULPS * ulp).all()), (ours - ref64).abs().max()
    rel = ((points[index] - vt.grid.min_tensor()) / vt.grid.voxel_size_tensor()).double()
    coord32 = torch.from_numpy(npz['output:probe_voxel_coord_float32'])
    assert bool(((rel - coord32).abs() <= GEOMETRY_ULPS * torch.finfo(torch.float32).eps * 256).all())
    coord64 = torch.from_numpy(npz['output:probe_voxel_coord'])
    assert bool(((rel - coord64).abs() <= 1e-4).all())
    coords, inside = voxel_coords(points[index], vt.grid.min, vt.grid.voxel_size, vt.grid.shape)
    assert torch.equal(coords, torch.from_numpy(npz['output:probe_voxel_idx_xyz'].astype(np.int64)))
    assert torch.equal(inside, torch.from_numpy(npz['output:probe_kept']))
    assert torch.equal(ranks[index], torch.from_numpy(npz['output:probe_rank'].astype(np.int64)))


@DTYPES
def test_volume_matches_fixture(fixture, dtype):
    npz = fixture.npz
    vt = _vt(fixture)
    rtol, atol_scale = TOLERANCES[dtype]
    depth, context = fixture.input('depth', dtype), fixture.input('context', dtype)
    plan = vt.build_plan(_feat_hw(fixture), img2grid=_img2grid(fixture, dtype))
    volume = vt.lift(depth, context, plan)
    assert volume.dtype == dtype
    volume = volume.permute(0, 1, 4, 3, 2)  # (B, C, X, Y, Z) -> the release's (B, C, Z, Y, X)
    fixture.check('voxel_feats', volume, rtol=rtol, atol_scale=atol_scale)
    vol64 = volume.double()
    for name, ours in (
        ('channel_sum', vol64.sum(dim=(0, 2, 3, 4))),
        ('channel_z_sum', vol64.sum(dim=(0, 3, 4))),
    ):
        ref = torch.from_numpy(npz[f'output:voxel_feats:{name}'])
        scale = float(vol64.abs().sum(dim=(0, 2, 3, 4)).max())  # cancellation: against the abs sums
        torch.testing.assert_close(ours, ref, rtol=0, atol=10 * max(rtol, atol_scale) * scale, msg=name)
    bev = vol64.sum(dim=(0, 1, 2))  # (Y, X)
    bev_ref = torch.from_numpy(npz['output:voxel_feats:bev_sum_over_c_z'].astype(np.float64))
    # stored as float32: its own rounding on top of ours
    f32 = float(torch.finfo(torch.float32).eps)
    torch.testing.assert_close(
        bev, bev_ref, rtol=max(rtol, f32), atol=max(atol_scale, f32) * float(bev_ref.abs().max()) * 10
    )
    occupied = vol64.ne(0).any(dim=1).flatten()
    assert int(occupied.sum()) == int(npz['output:voxel_feats:nonzero_voxel_count'])
    # The occupied voxels and their point counts come from the plan (the geometry alone).
    nx, ny, nz = vt.grid.shape
    vox = plan.voxel_index
    x, y, z = vox // (ny * nz), (vox // nz) % ny, vox % nz
    ranks, counts = torch.unique((z * ny + y) * nx + x, return_counts=True)
    ref_ranks = torch.from_numpy(npz['output:voxel_feats:occupied_voxel_rank'].astype(np.int64))
    ref_counts = torch.from_numpy(npz['output:voxel_feats:points_per_occupied_voxel'].astype(np.int64))
    assert ranks.numel() == int(npz['output:voxel_feats:occupied_voxel_count'])
    assert torch.equal(ranks, ref_ranks) and torch.equal(counts, ref_counts)
    assert int(counts.max()) == fixture.sidecar['checks']['max_points_per_voxel']


def test_plain_sum_pooling(fixture):
    """No mean, no normalisation: the volume's total equals sum(depth * context) over kept points."""
    vt = _vt(fixture)
    depth, context = fixture.input('depth'), fixture.input('context')
    plan = vt.build_plan(_feat_hw(fixture), img2grid=_img2grid(fixture, torch.float64))
    volume = vt.lift(depth, context, plan)
    rows = context.permute(0, 1, 3, 4, 2).reshape(-1, context.shape[2])
    expected = (depth.reshape(-1)[plan.point_index, None] * rows[plan.pixel_index]).sum(dim=0)
    torch.testing.assert_close(volume.sum(dim=(0, 2, 3, 4)), expected, rtol=1e-12, atol=1e-12)


def test_pipeline_builds_the_releases_image_to_ego(fixture):
    """``LaGSGridFrame('ego')``'s ``img2grid`` is inv(K' lidar2cam inv(lidar2ego)) of the stored
    cameras (each at its own timestamp), not inv(K' inv(cam2ego)); its ``cam2grid`` (the depth net's
    camera vector) is the static ``cam2ego``."""
    npz = fixture.npz
    k_orig = np.zeros((*npz['input:cam2img_orig_3x3'].shape[:2], 4, 4))
    k_orig[..., :3, :3] = npz['input:cam2img_orig_3x3']
    k_orig[..., 3, 3] = 1.0
    k_post = npz['input:cam2img_post_4x4']
    img_aug = k_post @ np.linalg.inv(k_orig)  # the eval ScaleAndCrop's pixel affine (K' = M K)
    # The fixture's ego frame may be moved by ego_perturbation P (identity in seed A; seed B: a random
    # yaw and translation). Whether the stored lidar2ego already holds P is not documented: take the
    # lidar2ego (stored, or P @ stored) that reproduces the stored ego_to_image in float64 (exactly
    # one must), then test our pipeline against the stored image_to_ego.
    pert = npz['input:ego_perturbation_4x4']
    candidates = [npz['input:lidar2ego_4x4']]
    if not np.array_equal(pert, np.eye(4)):
        candidates.append(pert @ npz['input:lidar2ego_4x4'])
    e2i = npz['input:ego_to_image_4x4_float64']
    fits = [
        c
        for c in candidates
        if np.allclose(k_post @ npz['input:lidar2cam_4x4'] @ np.linalg.inv(c), e2i, rtol=1e-12, atol=1e-9)
    ]
    assert len(fits) == 1, 'the stored cameras do not give the stored ego_to_image'
    lidar2ego = fits[0]
    cam2ego = npz['input:cam2ego_4x4'] if lidar2ego is candidates[0] else pert @ npz['input:cam2ego_4x4']
    for b in range(k_post.shape[0]):
        lidar2cam = npz['input:lidar2cam_4x4'][b]
        results = dict(
            lidar2cam=lidar2cam,
            lidar2img=img_aug[b] @ k_orig[b] @ lidar2cam,
            lidar2ego=lidar2ego,
            cam2ego=cam2ego[b],
        )
        out = LaGSGridFrame('ego').transform(results)
        ref64 = npz['input:image_to_ego_4x4_float64'][b]
        np.testing.assert_allclose(out['img2grid'], ref64, rtol=1e-12, atol=1e-12 * np.abs(ref64).max())
        ours32 = out['img2grid'].astype(np.float32)
        ref32 = npz['input:image_to_ego_4x4'][b]
        # one float32 rounding of values equal to 1e-12: at most one ulp apart
        np.testing.assert_array_less(np.abs(ours32 - ref32), np.spacing(np.abs(ref32)) * 1.01 + 1e-30)
        np.testing.assert_array_equal(out['cam2grid'], cam2ego[b])
        cam_only = npz['input:image_to_ego_4x4_cam2ego_only_float64'][b]
        np.testing.assert_allclose(
            np.abs(out['img2grid'] - cam_only).max(),
            fixture.sidecar['checks']['image_to_ego_minus_cam2ego_only_max_abs'],
            rtol=1e-9,
        )
