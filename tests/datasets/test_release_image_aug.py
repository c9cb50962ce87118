"""The released LaGS image transform in ``LaGSImageAug``: crop box, bottom alignment, K' in the
release's pixel-corner convention, antialiased resize, and one draw per sample / per clip."""

import numpy as np
import pytest
from mmdet3d.registry import DATASETS
from mmengine.registry import init_default_scope

from lags.datasets.transforms import LaGSImageAug
from lags.datasets.transforms.image_aug import AUG_SEED_KEY, crop_with_zero_fill, resize_antialiased

from .conftest import TINY_GRID

init_default_scope('mmdet3d')

RELEASE = dict(geometry='crop_resize', antialias=True, intrinsics_convention='corner')


def _frame(n=1, h=900, w=1600, img=None, **extra):
    k = np.eye(4)
    k[:3, :3] = [[1000.0, 0, 800.0], [0, 1000.0, 450.0], [0, 0, 1]]
    out = dict(
        img=np.zeros((n, h, w, 3), np.uint8) if img is None else img,
        cam2img=np.tile(k, (n, 1, 1)),
        lidar2cam=np.tile(np.eye(4), (n, 1, 1)),
        img_aug_mat=np.tile(np.eye(4), (n, 1, 1)),
    )
    out.update(extra)
    return out


def _mat(a):
    m = np.eye(4)
    m[:2, :3] = a
    return m


def test_release_test_transform_nuscenes_keeps_the_bottom_640_rows():
    """1600 x 900 -> 800 x 320: the box is the bottom 640 rows, K' = diag(0.5) with v shifted by 130."""
    img = np.zeros((1, 900, 1600, 3), np.uint8)
    img[0, :260] = 255  # rows above the box: must not reach the output
    img[0, 260:, :, 1] = 100
    out = LaGSImageAug(final_size=(320, 800), test_mode=True, **RELEASE)(_frame(img=img))
    assert out['img_aug_params'][0]['box'] == (260, 0, 640, 1600)
    np.testing.assert_array_equal(out['img_aug_mat'][0], _mat([[0.5, 0, 0], [0, 0.5, -130.0]]))
    assert out['img'].shape == (1, 320, 800, 3)
    np.testing.assert_array_equal(out['img'][0, ..., 0], 0)
    np.testing.assert_array_equal(out['img'][0, ..., 1], 100)
    np.testing.assert_allclose(out['lidar2img'][0], out['img_aug_mat'][0] @ out['cam2img'][0])


def test_release_test_geometry_equals_todays_nuscenes_test_geometry_in_pixel_centres():
    """The release's eval crop of nuScenes is today's default test transform (scale 0.5, bottom crop);
    written in pixel-centre coordinates the two matrices are equal."""
    ours = LaGSImageAug(final_size=(320, 800), test_mode=True)(_frame())['img_aug_mat'][0]
    release_centre = LaGSImageAug(
        final_size=(320, 800), test_mode=True, geometry='crop_resize', antialias=True
    )(_frame())['img_aug_mat'][0]
    np.testing.assert_allclose(release_centre, ours, atol=1e-12)
    np.testing.assert_allclose(ours, _mat([[0.5, 0, -0.25], [0, 0.5, -130.25]]), atol=1e-12)


def test_release_test_transform_waymo():
    """1920 x 1280 -> 704 x 256: fit = 1920 / 704, box height round(256 fit) = 698 at the bottom."""
    out = LaGSImageAug(final_size=(256, 704), test_mode=True, **RELEASE)(_frame(h=1280, w=1920))
    assert out['img_aug_params'][0]['box'] == (582, 0, 698, 1920)
    sx, sy = 704 / 1920, 256 / 698
    np.testing.assert_allclose(out['img_aug_mat'][0], _mat([[sx, 0, 0], [0, sy, -582 * sy]]), atol=1e-12)


def test_antialiased_resize_is_the_triangle_filter():
    """A 2x downscale with antialiased bilinear weights source pixels 2i-1 .. 2i+2 by 1:3:3:1 per axis."""
    x = np.random.default_rng(0).random((8, 16, 1))
    y = resize_antialiased(x, (4, 8))[..., 0]
    row = (x[3:7, 5:9, 0] * np.outer([1, 3, 3, 1], [1, 3, 3, 1])).sum() / 64
    assert y[2, 3] == pytest.approx(row, rel=1e-12)
    u8 = resize_antialiased(np.full((8, 16, 3), 200, np.uint8), (4, 8))
    assert u8.dtype == np.uint8 and (u8 == 200).all()


def test_antialiased_uint8_resize_rounds_half_to_even():
    """torchvision's uint8 path: float32 interpolation, then torch.round (half to even). Output column 1
    of a 2x downscale is (x1 + 3 x2 + 3 x3 + x4) / 8 = a / 2 for x = [0, a, a, 0, ...]: for a = 1, 3,
    5, 7 that is 0.5, 1.5, 2.5, 3.5 -> 0, 2, 2, 4 (rounding half up would give 1, 2, 3, 4)."""
    a = np.array([1, 3, 5, 7], np.uint8)
    img = np.zeros((2, 8, 4), np.uint8)
    img[:, 1:3] = a
    out = resize_antialiased(img, (1, 4))
    assert out.dtype == np.uint8
    np.testing.assert_array_equal(out[0, 1], [0, 2, 2, 4])


def test_crop_with_zero_fill_pads_outside_the_image():
    img = np.arange(12).reshape(3, 4, 1)
    out = crop_with_zero_fill(img, 1, 2, 3, 4)
    assert out.shape == (3, 4, 1)
    np.testing.assert_array_equal(out[:2, :2, 0], img[1:3, 2:4, 0])
    assert (out[2:] == 0).all() and (out[:, 2:] == 0).all()


@pytest.mark.parametrize('seed', range(8))
def test_release_training_crop_is_bottom_aligned_and_zero_fills_past_the_right_edge(seed):
    aug = LaGSImageAug(final_size=(320, 800), resize_range=(0.47, 0.625), rotate_range=(0.0, 0.0), **RELEASE)
    img = np.full((1, 900, 1600, 3), 50, np.uint8)
    out = aug(_frame(img=img, **{AUG_SEED_KEY: seed}))
    p = out['img_aug_params'][0]
    top, left, bh, bw = p['box']
    assert (bh, bw) == (round(320 / p['scale']), round(800 / p['scale']))
    assert top == 900 - bh  # h_offset 1.0
    assert 0 <= left <= max(1600 - bw, 0)
    sx, sy = 800 / bw, 320 / bh
    a = np.array([[sx, 0, -left * sx], [0, sy, -top * sy]])
    if p['flip']:
        a = np.array([[-1.0, 0, 800], [0, 1, 0]]) @ np.vstack([a, [0, 0, 1]])
    np.testing.assert_allclose(out['img_aug_mat'][0], _mat(a), atol=1e-9)


def test_release_training_box_wider_than_the_image_is_zero_filled_on_the_right():
    """Scale 0.47: the box is round(800 / 0.47) = 1702 > 1600 columns wide, so it starts at column 0
    and its last 102 columns are black (torchvision's crop pads with zeros)."""
    aug = LaGSImageAug(
        final_size=(320, 800), resize_range=(0.47, 0.47), flip_prob=0.0, rotate_range=(0.0, 0.0), **RELEASE
    )
    out = aug(_frame(img=np.full((1, 900, 1600, 3), 50, np.uint8), **{AUG_SEED_KEY: 0}))
    assert out['img_aug_params'][0]['box'] == (900 - 681, 0, 681, 1702)
    edge = 1600 * 800 / 1702  # output column of the image's right edge, ~752.1
    assert (out['img'][0, :, int(np.ceil(edge)) + 1 :] == 0).all()
    assert (out['img'][0, :, : int(edge) - 1] == 50).all()


@pytest.mark.parametrize('convention', ['centre', 'corner'])
def test_projection_follows_the_augmented_pixel(convention):
    """A bright spot where a 3D point projects: after crop_resize + flip + rotation, the point projected
    with the new lidar2img lands on the spot. In the corner convention cam2img itself is read as
    projecting to corner coordinates, so the spot's centre pixel (u, v) sits at (u + 0.5, v + 0.5)."""
    aug = LaGSImageAug(
        final_size=(48, 64), resize_range=(0.6, 0.6), flip_prob=1.0, rotate_range=(6.0, 6.0),
        geometry='crop_resize', antialias=True, intrinsics_convention=convention,
    )  # fmt: skip
    img = np.zeros((1, 96, 128, 3), np.uint8)
    u, v = 70, 60
    img[0, v - 1 : v + 2, u - 1 : u + 2] = 255
    r = _frame(img=img, h=96, w=128)
    k = r['cam2img'][0]
    half = 0.5 if convention == 'corner' else 0.0
    point = np.linalg.inv(k[:3, :3]) @ np.array([u + half, v + half, 1.0]) * 3.0
    out = aug(r)
    q = out['lidar2img'][0] @ np.array([*point, 1.0])
    up, vp = q[:2] / q[2] - half
    im = out['img'][0, ..., 0].astype(float)
    m = im > 0.2 * im.max()
    cy, cx = (np.argwhere(m) * im[m][:, None]).sum(0) / im[m].sum()
    assert abs(cx - up) < 0.3 and abs(cy - vp) < 0.3


def test_one_draw_shared_by_the_cameras_rotation_per_camera():
    aug = LaGSImageAug(final_size=(32, 64), share_across_cameras=('crop', 'flip'), **RELEASE)
    out = aug(_frame(n=6, h=96, w=160))
    p = out['img_aug_params']
    assert len({q['box'] for q in p}) == 1 and len({q['flip'] for q in p}) == 1
    assert len({q['rotate'] for q in p}) == 6
    per_camera = LaGSImageAug(final_size=(32, 64), **RELEASE)(_frame(n=6, h=96, w=160))['img_aug_params']
    assert len({q['box'] for q in per_camera}) > 1


def test_shared_draws_for_the_default_geometry():
    aug = LaGSImageAug(final_size=(32, 64), share_across_cameras=('crop', 'flip', 'rotate'))
    p = aug(_frame(n=4, h=96, w=160))['img_aug_params']
    assert all(q == p[0] for q in p)


def test_seed_key_makes_the_draws_repeatable_and_leaves_the_global_rng_alone():
    aug = LaGSImageAug(final_size=(32, 64), **RELEASE)
    np.random.seed(1)  # noqa: NPY002
    before = np.random.get_state()[1].copy()  # noqa: NPY002
    a = aug(_frame(n=3, h=96, w=160, **{AUG_SEED_KEY: 7}))['img_aug_mat']
    assert (np.random.get_state()[1] == before).all()  # noqa: NPY002
    b = aug(_frame(n=3, h=96, w=160, **{AUG_SEED_KEY: 7}))['img_aug_mat']
    c = aug(_frame(n=3, h=96, w=160, **{AUG_SEED_KEY: 8}))['img_aug_mat']
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    ignored = LaGSImageAug(final_size=(32, 64), seed_key=None, **RELEASE)
    d = ignored(_frame(n=3, h=96, w=160, **{AUG_SEED_KEY: 7}))['img_aug_mat']
    assert not np.allclose(a, d)


@pytest.mark.parametrize(
    'kwargs, match',
    [
        (dict(geometry='warp'), 'geometry must be one of'),
        (dict(share_across_cameras=('scale',)), "unknown draws \\['scale'\\]"),
        (dict(intrinsics_convention='edge'), 'intrinsics_convention must be one of'),
        (dict(geometry='crop_resize', test_scale=0.5), 'test_scale applies to'),
        (dict(h_offset_range=(0.5, 1.2)), 'h_offset_range'),
        (dict(test_h_offset=-0.1), 'test_h_offset'),
    ],
)
def test_bad_options_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        LaGSImageAug(**kwargs)


def _clip_pipeline():
    return [
        dict(type='LoadPointsFromFile', coord_type='LIDAR', load_dim=5, use_dim=5),
        dict(type='LaGSLoadMultiViewImages'),
        dict(type='LaGSImageAug', final_size=(16, 32), resize_range=(0.6, 0.9), flip_prob=0.0,
             rotate_range=(0.0, 0.0), share_across_cameras=('crop',), **RELEASE),
        dict(type='LaGSPointsToDepth'),
        dict(type='LaGSLoadOccPanopticGT', grid_shape=TINY_GRID),
        dict(type='LaGSPackOccInputs'),
    ]  # fmt: skip


@pytest.mark.parametrize('shared', [True, False])
def test_clip_frames_share_one_augmentation(tiny_world, shared):
    ds = DATASETS.build(
        dict(
            type='Occ3DPanopticNuScenesDataset', data_root=tiny_world, ann_file='synthetic_infos_train.pkl',
            pipeline=_clip_pipeline(), num_frames=3, clip_shared_aug=shared,
        )
    )  # fmt: skip
    np.random.seed(0)  # noqa: NPY002
    items = [ds[i] for i in range(3)]
    for item in items:
        mats = [np.asarray(s.metainfo['img_aug_mat']) for s in item['data_samples']]
        same = all(np.array_equal(m, mats[0]) for m in mats)
        assert same == shared
    firsts = [np.asarray(item['data_samples'][0].metainfo['img_aug_mat']) for item in items]
    assert not all(np.array_equal(f, firsts[0]) for f in firsts)  # a fresh draw per clip
