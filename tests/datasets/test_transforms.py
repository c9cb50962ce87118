import glob
import os.path as osp
import pickle

import numpy as np
import pytest
import torch

from lags.datasets.transforms import (
    LaGSImageAug,
    LaGSLoadMultiViewImages,
    LaGSLoadOccPanopticGT,
    LaGSPackOccInputs,
    LaGSPointsToDepth,
    points_to_depth_maps,
)

K = np.array([[100.0, 0, 63.5], [0, 100.0, 47.5], [0, 0, 1]])


def _frame(h=96, w=128):
    k4 = np.eye(4)
    k4[:3, :3] = K
    return dict(
        img=np.zeros((1, h, w, 3), np.uint8),
        cam2img=k4[None],
        lidar2cam=np.eye(4)[None],
        img_aug_mat=np.eye(4)[None],
        img_shape=(h, w),
    )


def _project(lidar2img, p):
    q = lidar2img @ np.array([*p, 1.0])
    return q[:2] / q[2]


@pytest.mark.parametrize(
    'params',
    [
        dict(scale=0.5, crop=(3, 5), flip=False, rotate=0.0),
        dict(scale=0.75, crop=(10, 20), flip=True, rotate=0.0),
        dict(scale=0.6, crop=(4, 7), flip=True, rotate=7.0),
    ],
)
def test_projection_follows_the_augmented_pixel(params, monkeypatch):
    """A bright 3x3 spot where a 3D point projects: after augmentation, the projection of the point
    with the updated lidar2img lands on the spot's intensity peak."""
    aug = LaGSImageAug(final_size=(48, 64))
    r = _frame()
    u, v = 90, 30  # the point projects exactly onto this pixel centre (lidar2cam = I)
    point = np.linalg.inv(K) @ np.array([u, v, 1.0]) * 2.0
    np.testing.assert_allclose(_project(r['cam2img'][0], point), [u, v])
    r['img'][0, v - 1 : v + 2, u - 1 : u + 2] = 255
    h, w = r['img'].shape[1:3]
    nh, nw = round(h * params['scale']), round(w * params['scale'])
    fixed = dict(resized=(nh, nw), crop=params['crop'], flip=params['flip'], rotate=params['rotate'])
    monkeypatch.setattr(aug, 'sample_params', lambda hh, ww: fixed)
    out = aug(r)
    up, vp = _project(out['lidar2img'][0], point)
    img = out['img'][0, ..., 0].astype(float)
    vv, uu = np.unravel_index(np.argmax(img), img.shape)
    # peak within half a pixel; intensity-weighted centroid within 0.3 px
    assert abs(uu - up) <= 1 and abs(vv - vp) <= 1
    m = img > 0.2 * img.max()
    cy, cx = (np.argwhere(m) * img[m][:, None]).sum(0) / img[m].sum()
    assert abs(cx - up) < 0.3 and abs(cy - vp) < 0.3
    assert out['img'].shape == (1, 48, 64, 3)
    np.testing.assert_allclose(out['lidar2img'][0], out['img_aug_mat'][0] @ r['cam2img'][0])


def test_test_mode_matrix_is_the_hand_computed_resize_and_crop():
    aug = LaGSImageAug(final_size=(40, 64), test_mode=True)
    out = aug(_frame())  # scale 64 / 128 = 0.5, resized 48 x 64, bottom crop y0 = 8, x0 = 0
    s = 0.5
    expect = np.array([[s, 0, 0.5 * s - 0.5, 0], [0, s, 0.5 * s - 0.5 - 8, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    np.testing.assert_allclose(out['img_aug_mat'][0], expect)
    assert out['img_aug_params'][0]['flip'] is False


def test_training_draws_vary_and_are_seeded():
    aug = LaGSImageAug(final_size=(40, 64))
    np.random.seed(0)  # noqa: NPY002  (the transform draws from the global RNG mmengine seeds)
    a = aug(_frame())['img_aug_mat']
    np.random.seed(0)  # noqa: NPY002  (the transform draws from the global RNG mmengine seeds)
    b = aug(_frame())['img_aug_mat']
    c = aug(_frame())['img_aug_mat']
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_depth_map_nearest_return_wins_and_range():
    k4 = np.eye(4)
    k4[:3, :3] = K
    pts = np.array([[0.0, 0.0, 10.0], [0.0, 0.0, 5.0], [0.0, 0.0, 50.0], [1.0, 0.5, 4.0], [0, 0, -3.0]])
    d = points_to_depth_maps(pts, k4[None], (96, 128), (1.0, 45.0))
    assert d.shape == (1, 96, 128) and d.dtype == np.float32
    assert d[0, 48, 64] == 5.0  # round(47.5) = 48 (banker's rounding), round(63.5) = 64; nearest of 10, 5
    assert d[0, round(47.5 + 100 * 0.5 / 4), round(63.5 + 100 / 4)] == 4.0
    assert (d > 0).sum() == 2  # 50 m is out of range, -3 m is behind the camera


@pytest.fixture
def demo_results(nuscenes_demo_dir):
    (pkl,) = glob.glob(osp.join(nuscenes_demo_dir, '*.pkl'))
    with open(pkl, 'rb') as f:
        info = pickle.load(f)['data_list'][0]
    for cam in info['images'].values():
        cam['img_path'] = osp.join(nuscenes_demo_dir, cam['img_path'])
    pts = np.fromfile(osp.join(nuscenes_demo_dir, info['lidar_points']['lidar_path']), np.float32).reshape(
        -1, 5
    )
    info['points'] = pts
    return info


def test_demo_images_and_depth(demo_results):
    r = LaGSLoadMultiViewImages()(demo_results)
    assert r['img'].shape == (6, 900, 1600, 3) and r['img'].dtype == np.uint8
    k = np.array(demo_results['images']['CAM_FRONT']['cam2img'])
    np.testing.assert_allclose(r['cam2img'][0, :3, :3], k)
    np.testing.assert_allclose(r['lidar2img'], r['cam2img'] @ r['lidar2cam'])
    # cam2ego of the info equals lidar2ego @ inv(lidar2cam) up to the ego motion between sensors
    np.testing.assert_allclose(
        r['cam2ego'][0][:3, :3], (r['lidar2ego'] @ np.linalg.inv(r['lidar2cam'][0]))[:3, :3], atol=2e-3
    )
    r = LaGSImageAug(final_size=(320, 800), test_mode=True)(r)
    r = LaGSPointsToDepth()(r)
    d = r['gt_depth']
    assert d.shape == (6, 320, 800) and d.dtype == np.float32
    valid = d > 0
    assert valid.sum() > 6 * 1000 and d[valid].min() >= 1.0 and d[valid].max() <= 45.0
    # plausible pixels: returns lie on the ground and objects, i.e. mostly below the horizon row
    horizon = r['img_aug_mat'][0] @ r['cam2img'][0] @ np.array([0, 0, 1.0, 1.0])
    rows = np.nonzero(valid[0])[0]
    assert np.mean(rows > horizon[1] - 20) > 0.7
    # the nearest return: re-projecting the kept points reproduces the stored depths
    pts = demo_results['points'][:, :3].astype(np.float64)
    q = (r['lidar2img'][0] @ np.c_[pts, np.ones(len(pts))].T).T
    ok = (q[:, 2] >= 1) & (q[:, 2] <= 45)
    uv = np.round(q[ok, :2] / q[ok, 2:3]).astype(int)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < 800) & (uv[:, 1] >= 0) & (uv[:, 1] < 320)
    uv, z = uv[inside], q[ok, 2][inside]
    ref = np.full((320, 800), np.inf)
    np.minimum.at(ref, (uv[:, 1], uv[:, 0]), z)
    ref[np.isinf(ref)] = 0
    np.testing.assert_allclose(d[0], ref, rtol=1e-6)


def _npz(tmp_path, grid=(4, 3, 2), **over):
    data = dict(
        semantics=np.full(grid, 17, np.uint8),
        instances=np.zeros(grid, np.int32),
        mask_camera=np.ones(grid, np.uint8),
        mask_lidar=np.zeros(grid, np.uint8),
    )
    data['semantics'][0, 0, 0] = 4
    data['instances'][0, 0, 0] = 3
    data.update(over)
    data = {k: v for k, v in data.items() if v is not None}
    path = str(tmp_path / 'labels.npz')
    np.savez(path, **data)
    return dict(occ_path=path, token='tok')


def test_occ_gt_loading_keys_and_dtypes(tmp_path):
    r = LaGSLoadOccPanopticGT(grid_shape=(4, 3, 2))(_npz(tmp_path))
    assert r['gt_pano_sem'].dtype == np.int64 and r['gt_pano_sem'][0, 0, 0] == 4
    assert r['gt_pano_inst'].dtype == np.int64 and r['gt_pano_inst'][0, 0, 0] == 3
    assert r['mask_camera'].dtype == bool and r['mask_camera'].all() and not r['mask_lidar'].any()


@pytest.mark.parametrize(
    'over, err, msg',
    [
        (dict(semantics=np.full((4, 3, 3), 17, np.uint8)), ValueError, r'semantics has shape \(4, 3, 3\)'),
        (dict(semantics=np.full((4, 3, 2), 1.5)), TypeError, 'semantics must be integer'),
        (dict(semantics=np.full((4, 3, 2), 21, np.uint8)), ValueError, r'class ids \[21\]'),
        (dict(instances=None), KeyError, r"missing keys \['instances'\]"),
        (dict(mask_camera=np.full((4, 3, 2), 2, np.uint8)), ValueError, 'mask_camera must hold 0/1'),
        (dict(instances=np.full((4, 3, 2), -1, np.int32)), ValueError, 'negative ids'),
    ],
)
def test_occ_gt_loading_rejects_bad_files(tmp_path, over, err, msg):
    r = _npz(tmp_path, **over)
    with pytest.raises(err, match=msg) as e:
        LaGSLoadOccPanopticGT(grid_shape=(4, 3, 2))(r)
    assert 'labels.npz' in str(e.value)


def test_occ_gt_loading_missing_file_and_ignore_label(tmp_path):
    with pytest.raises(FileNotFoundError, match='nowhere/labels.npz'):
        LaGSLoadOccPanopticGT()(dict(occ_path=str(tmp_path / 'nowhere' / 'labels.npz')))
    sem = np.full((4, 3, 2), 255, np.uint8)
    r = LaGSLoadOccPanopticGT(grid_shape=(4, 3, 2))(_npz(tmp_path, semantics=sem))
    assert (r['gt_pano_sem'] == 255).all()


def test_pack_puts_targets_in_fields_and_frame_keys_in_metainfo():
    r = _frame(8, 10)
    r.update(
        gt_pano_sem=np.zeros((4, 3, 2), np.int64),
        gt_pano_inst=np.ones((4, 3, 2), np.int64),
        mask_camera=np.ones((4, 3, 2), bool),
        gt_depth=np.zeros((1, 8, 10), np.float32),
        token='t0',
        scene_token='s0',
        frame_idx=3,
        sequence_start=np.True_,
        ego2global=np.eye(4),
    )
    out = LaGSPackOccInputs()(r)
    assert out['inputs']['img'].shape == (1, 3, 8, 10)
    s = out['data_samples']
    assert s.gt_pano_inst.dtype == torch.int64 and s.mask_camera.dtype == torch.bool
    assert s.gt_depth.shape == (1, 8, 10)
    assert (
        s.metainfo['token'] == 't0' and s.metainfo['frame_idx'] == 3 and s.metainfo['sequence_start'] is True
    )
    assert s.gt_instances_3d.bboxes_3d.tensor.shape == (0, 9) and len(s.gt_instances_3d.labels_3d) == 0
    d = s.to_dict()  # what a metric receives
    assert {'scene_token', 'frame_idx', 'token', 'gt_pano_sem', 'gt_pano_inst', 'mask_camera'} <= set(d)


def test_mixed_camera_sizes_are_rejected_or_padded_without_moving_pixels(tmp_path):
    import cv2

    big = np.random.default_rng(0).integers(0, 255, (12, 20, 3), dtype=np.uint8)
    small = np.random.default_rng(1).integers(0, 255, (8, 20, 3), dtype=np.uint8)
    images = {}
    for name, img in (('CAM_A', big), ('CAM_B', small)):
        path = str(tmp_path / f'{name}.png')
        cv2.imwrite(path, img)
        images[name] = dict(img_path=path, cam2img=np.eye(3), lidar2cam=np.eye(4))
    results = dict(images=images, ego2global=np.eye(4), token='t0')
    with pytest.raises(ValueError, match='pad_to_common_size'):
        LaGSLoadMultiViewImages(camera_names=('CAM_A', 'CAM_B'))(dict(results))
    out = LaGSLoadMultiViewImages(camera_names=('CAM_A', 'CAM_B'), pad_to_common_size=True)(dict(results))
    assert out['img'].shape == (2, 12, 20, 3)
    np.testing.assert_array_equal(out['img'][1, :8], small)  # pixels stay where they were
    assert not out['img'][1, 8:].any()
    np.testing.assert_array_equal(out['img'][0], big)


def test_load_images_resize_to_stretches_and_scales_the_intrinsics(tmp_path):
    """The release's Waymo loader: side images stretched to the front cameras' size, K rows 0 / 1
    scaled alike, so a 3-D point still lands on the same image content (pixel-corner convention)."""
    import cv2

    front = np.zeros((12, 20, 3), np.uint8)
    side = np.zeros((6, 20, 3), np.uint8)
    side[2:4, 8:12] = 255  # a bright patch: rows 2-3 of 6 -> rows 4-7 of 12
    k = np.array([[10.0, 0.0, 10.0], [0.0, 10.0, 3.0], [0.0, 0.0, 1.0]])
    images = {}
    for name, img in (('CAM_FRONT', front), ('CAM_SIDE', side)):
        path = str(tmp_path / f'{name}.png')
        cv2.imwrite(path, img)
        images[name] = dict(img_path=path, cam2img=k, lidar2cam=np.eye(4))
    results = dict(images=images, ego2global=np.eye(4), token='t0')
    out = LaGSLoadMultiViewImages(camera_names=('CAM_FRONT', 'CAM_SIDE'), resize_to=(12, 20))(dict(results))
    assert out['img'].shape == (2, 12, 20, 3)
    np.testing.assert_allclose(out['cam2img'][0, :3, :3], k)  # already that size: untouched
    np.testing.assert_allclose(out['cam2img'][1, :3, :3], np.diag([1.0, 2.0, 1.0]) @ k)
    # bilinear x2 (align_corners=False): output row i samples input row (i + 0.5) / 2 - 0.5, so the
    # patch (input rows 2-3) covers output rows 4-7 with quarter-weight edges (hand-computed)
    expected = [0, 0, 0, 64, 191, 255, 255, 191, 64, 0, 0, 0]
    np.testing.assert_array_equal(out['img'][1, :, 10, 0], expected)
    point = np.array([0.0, 0.0, 1.0])  # on the optical axis: (cx, cy) before and after
    uv = out['cam2img'][1, :3, :3] @ point
    assert uv[1] / uv[2] == pytest.approx(6.0) and uv[0] / uv[2] == pytest.approx(10.0)
    with pytest.raises(ValueError, match=r'resize_to must be \(H, W\)'):
        LaGSLoadMultiViewImages(resize_to=(12,))


# --- channel order: the network sees B, G, R, as in the release ---------------------------------
#: The release's NormalizeImages (config/experiment/lags/data/*.yaml), channels B, G, R.
RELEASE_MEAN_BGR = (103.53, 116.28, 123.675)
RELEASE_STD_BGR = (57.375, 57.12, 58.395)
#: Every model config that loads camera images.
IMAGE_CONFIGS = sorted(
    glob.glob(osp.join(osp.dirname(__file__), '..', '..', 'configs', 'lags', '*.py'))
    + glob.glob(osp.join(osp.dirname(__file__), '..', '..', 'configs', 'baselines', '*.py'))
)


def _pipeline_step(pipeline, name):
    (step,) = [dict(s) for s in pipeline if s['type'] == name]
    return step


@pytest.mark.parametrize('config', IMAGE_CONFIGS, ids=lambda p: osp.basename(p)[:-3])
def test_network_sees_b_g_r_with_the_release_mean_std(config, tmp_path):
    """A file whose pixels are R=200, G=100, B=50 (written by PIL, which knows nothing of mmcv's order)
    through the config's own loader and data preprocessor: the first conv's input channel 0 is the
    blue one, normalised by the release's blue mean / std. The former RGB convention
    (``bgr_to_rgb=True`` with RGB mean / std) puts red in channel 0 and fails here."""
    from mmdet3d.registry import MODELS, TRANSFORMS
    from mmdet3d.structures import Det3DDataSample
    from mmengine.config import Config
    from PIL import Image

    cfg = Config.fromfile(config)
    rgb = (200, 100, 50)
    steps = {}
    for split in ('train_dataloader', 'test_dataloader'):
        if split in cfg and 'pipeline' in cfg[split].dataset:
            steps[split] = _pipeline_step(cfg[split].dataset.pipeline, 'LaGSLoadMultiViewImages')
    assert steps, f'{config}: no image loader in the train / test pipelines'
    assert all(s == next(iter(steps.values())) for s in steps.values()), (
        f'{config}: train / test loaders differ'
    )
    load = TRANSFORMS.build(next(iter(steps.values())))
    images = {}
    for cam in load.camera_names:
        path = str(tmp_path / f'{cam}.png')
        Image.new('RGB', (8, 4), rgb).save(path)
        images[cam] = dict(img_path=path, cam2img=np.eye(3), lidar2cam=np.eye(4))
    results = load(dict(images=images, ego2global=np.eye(4), token='bgr'))
    np.testing.assert_array_equal(results['img'][0, 0, 0], rgb[::-1])  # the loader yields B, G, R
    img = torch.from_numpy(np.ascontiguousarray(results['img'].transpose(0, 3, 1, 2)))
    preprocessor = MODELS.build(cfg.model.data_preprocessor)
    out = preprocessor(dict(inputs=dict(img=[img]), data_samples=[Det3DDataSample()]))['inputs']['imgs']
    expected = (torch.tensor(rgb[::-1], dtype=torch.float32) - torch.tensor(RELEASE_MEAN_BGR)) / torch.tensor(
        RELEASE_STD_BGR
    )
    torch.testing.assert_close(out[0, :, :, 0, 0], expected.expand(len(load.camera_names), 3), rtol=0, atol=0)
