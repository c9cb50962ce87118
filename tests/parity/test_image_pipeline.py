"""The release's test-time image path (fixture ``image_pipeline``) through our configured pipeline.

The release loads each camera with PIL as R, G, B, flips it to B, G, R (``LoadImages(mode: bgr)``),
crops and resizes with torchvision's antialiased ``resized_crop`` on uint8 (float32 interpolation,
round half to even), normalises with the B, G, R mean / std and pads to a multiple of 32. Ours is
the paper nuScenes config's test pipeline (``LaGSLoadMultiViewImages`` -> ``LaGSImageAug`` ->
``LaGSPackOccInputs``) and its model's data preprocessor, built from the config file, so that the
test checks what a user of ``tools/test.py`` gets. Two cases: synthetic images regenerated from the
fixtures' input rule (written as lossless PNG files for our loader) and the demo keyframe's JPEGs.

Every seed, shape, camera order and config value comes from the sidecar (``FIXTURES.md``, section
"Test-time data and op fixtures"): the uint8 resize and the float32 network input are compared
bit for bit (their sha256), the intrinsics K' = M K and the crop / pad parameters to float64
rounding. The float64 variants may differ from the release only where the sidecar says they can:
the resize at the listed edge-tie pixels, the normalisation by its stated float32 error.
"""

from __future__ import annotations

import glob
import hashlib
import os.path as osp
import pickle
import re
import zlib

import cv2
import numpy as np
import pytest
import torch
from mmdet3d.registry import MODELS, TRANSFORMS
from mmdet3d.structures import Det3DDataSample
from mmengine.config import Config
from mmengine.registry import init_default_scope

import lags  # noqa: F401  (registration)
from lags.datasets.transforms.image_aug import crop_with_zero_fill, resize_antialiased
from tests.conftest import NUSCENES_DEMO, REPO_ROOT
from tests.parity.official import Fixture

init_default_scope('mmdet3d')

STAGE = 'image_pipeline'
#: The paper config of the fixtures' experiment (lags_2s-v99-nusc-f3): its test pipeline and model.
PAPER_CONFIG = osp.join(REPO_ROOT, 'configs', 'lags', 'lags-2s_v99_8xb1-12e_occ3d-nus-panoptic-stage2.py')
#: Pipeline steps of ours that the release's image path corresponds to, in order.
IMAGE_STEPS = ('LaGSLoadMultiViewImages', 'LaGSImageAug', 'LaGSPackOccInputs')


# ----------------------------------------------------------------------------- fixture and config
@pytest.fixture(scope='module')
def fx() -> Fixture:
    return Fixture(STAGE)


@pytest.fixture(scope='module')
def paper_cfg() -> Config:
    return Config.fromfile(PAPER_CONFIG)


def _seed(fx: Fixture) -> str:
    side = fx.sidecar
    for key in ('input_seed', 'weight_seed', 'seed'):
        if key in side:
            return str(side[key])
    raise KeyError(f'{STAGE}.json has none of input_seed / weight_seed / seed')


def _syn_shape(fx: Fixture) -> tuple[int, ...]:
    """The synthetic input's shape as the sidecar's input rule states it (``size=(N, 3, H, W)``)."""
    text = fx.sidecar['inputs']['syn']
    match = re.search(r'size=\(([\d,\s]+)\)', text)
    if match is None:
        raise ValueError(f'{STAGE}.json inputs.syn states no size=(...): {text[:200]!r}')
    return tuple(int(v) for v in match.group(1).split(','))


def _cameras(fx: Fixture) -> list[str]:
    return list(fx.sidecar['config']['LoadImages']['channels'])


def _sha256(array: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(array).tobytes()).hexdigest()


@pytest.fixture(scope='module')
def syn_rgb(fx: Fixture) -> np.ndarray:
    """The synthetic images, [N, R G B, H, W] uint8, checked against the stored hash and sample."""
    rng = np.random.default_rng(zlib.crc32(f'{_seed(fx)}:input:{STAGE}.images_rgb'.encode()))
    images = rng.integers(0, 256, size=_syn_shape(fx), dtype=np.uint8)
    stored = bytes(fx.npz['input:syn:images_rgb_u8:sha256'].astype(np.uint8)).hex()
    assert _sha256(images) == stored == fx.sidecar['checks']['syn']['sha256_input_rgb_u8'], (
        'the regenerated synthetic images differ from the fixture (input rule or seed)'
    )
    idx = fx.npz['input:syn:images_rgb_u8:sample_idx']
    np.testing.assert_array_equal(images.reshape(-1)[idx], fx.npz['input:syn:images_rgb_u8:sample_val'])
    return images


def _image_steps(cfg: Config) -> list[dict]:
    """The config's test-pipeline dicts of :data:`IMAGE_STEPS`, in order."""
    pipeline = cfg.test_dataloader.dataset.pipeline
    steps = []
    for name in IMAGE_STEPS:
        found = [dict(step) for step in pipeline if step['type'] == name]
        assert len(found) == 1, f'{PAPER_CONFIG}: test pipeline has {len(found)} {name} steps'
        steps.append(found[0])
    return steps


def _info(paths: list[str], cameras: list[str], cam2img: np.ndarray) -> dict:
    images = {
        cam: dict(img_path=path, cam2img=k.tolist(), lidar2cam=np.eye(4).tolist())
        for cam, path, k in zip(cameras, paths, cam2img)
    }
    return dict(images=images, ego2global=np.eye(4), token=STAGE)


def _run_ours(cfg: Config, info: dict) -> dict:
    """Our configured image path: loader -> test crop / resize -> pack -> data preprocessor.

    Returns the transforms' results (``img`` (N, H', W', 3) uint8 B, G, R after the crop / resize,
    ``img_aug_mat``, ``cam2img``, ``img_aug_params``, ``img_shape``), ``loaded`` (N, H, W, 3) the
    loader's uint8, ``net_input`` (N, 3, H', W') float32, the ``preprocessor`` and its ``sample``.
    """
    load, aug, pack = (TRANSFORMS.build(step) for step in _image_steps(cfg))
    results = load(info)
    loaded = results['img']
    results = aug(results)
    raw = {k: results[k] for k in ('img', 'img_aug_mat', 'cam2img', 'img_aug_params', 'img_shape')}
    raw['loaded'] = loaded
    packed = pack(results)
    preprocessor = MODELS.build(cfg.model.data_preprocessor)
    data = preprocessor(
        dict(inputs=dict(img=[packed['inputs']['img']]), data_samples=[packed['data_samples']])
    )
    (net_input,) = data['inputs']['imgs']
    raw.update(net_input=net_input, preprocessor=preprocessor, sample=data['data_samples'][0])
    return raw


@pytest.fixture(scope='module')
def syn_ours(fx, paper_cfg, syn_rgb, tmp_path_factory) -> dict:
    folder = tmp_path_factory.mktemp(STAGE)
    paths = []
    for cam, img in zip(_cameras(fx), syn_rgb):
        path = str(folder / f'{cam}.png')
        # cv2 writes B, G, R arrays: the file then holds the rule's R, G, B pixels losslessly
        assert cv2.imwrite(
            path, np.ascontiguousarray(img.transpose(1, 2, 0)[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 1]
        )
        paths.append(path)
    return _run_ours(paper_cfg, _info(paths, _cameras(fx), fx.npz['input:syn:cam2img_3x3']))


@pytest.fixture(scope='module')
def demo_ours(fx, paper_cfg) -> dict:
    if 'output:demo:resized_u8:shape' not in fx.npz:
        pytest.skip(f'{STAGE}: this fixture set has no demo JPEG case')
    pkls = sorted(glob.glob(osp.join(NUSCENES_DEMO, '*.pkl')))
    if len(pkls) != 1:
        pytest.skip(f'the nuScenes demo keyframe ({NUSCENES_DEMO}) is absent')
    with open(pkls[0], 'rb') as f:
        info = pickle.load(f)['data_list'][0]
    cameras = _cameras(fx)
    cams = [info['images'][c] for c in cameras]
    cam2img = np.array([c['cam2img'] for c in cams], dtype=np.float64)[:, :3, :3]
    np.testing.assert_array_equal(cam2img, fx.npz['input:demo:cam2img_3x3'], err_msg='demo pkl cam2img')
    paths = [osp.join(NUSCENES_DEMO, c['img_path']) for c in cams]
    return _run_ours(paper_cfg, _info(paths, cameras, cam2img))


def _case(request, name: str) -> dict:
    return request.getfixturevalue(f'{name}_ours')


CASES = ('syn', 'demo')


# ----------------------------------------------------------------------------- configuration
def test_paper_config_holds_the_releases_image_settings(fx, paper_cfg):
    """Camera order, crop size and offset, antialiasing, mean / std (B, G, R), no channel flip and the
    pad divisor of the paper config are the release's (the sidecar's ``config``)."""
    release = fx.sidecar['config']
    load, aug, _ = _image_steps(paper_cfg)
    assert list(load['camera_names']) == release['LoadImages']['channels']
    assert release['LoadImages']['mode'] == 'bgr'
    crop = release['ScaleAndCropImages']
    assert list(aug['final_size']) == list(crop['size']) and aug['test_mode'] is True
    assert aug['test_h_offset'] == crop['h_offset']
    assert aug['geometry'] == 'crop_resize' and aug['intrinsics_convention'] == 'corner'
    assert aug['antialias'] is crop['antialias'] and crop['interpolation'] == 'BILINEAR'
    assert aug.get('interpolation', 'linear') == 'linear'
    pre = paper_cfg.model.data_preprocessor
    norm = release['NormalizeImages']
    assert list(pre['mean']) == norm['mean'] and list(pre['std']) == norm['std']
    assert pre.get('bgr_to_rgb', False) is False and pre.get('rgb_to_bgr', False) is False
    assert pre['pad_size_divisor'] == release['PadImages']['divisor']
    assert pre.get('pad_value', 0) == release['PadImages']['value']


# ----------------------------------------------------------------------------- decoding
def test_demo_jpegs_decode_to_the_fixtures_pixels(fx, demo_ours):
    """Our loader (mmcv / cv2, B, G, R) decodes the demo JPEGs to the release's PIL pixels, flipped."""
    cameras = _cameras(fx)
    rgb = np.ascontiguousarray(demo_ours['loaded'][..., ::-1].transpose(0, 3, 1, 2))
    checks = fx.sidecar['checks']['demo_decoder']
    got = {cam: _sha256(rgb[i]) for i, cam in enumerate(cameras)}
    assert got == {cam: checks['sha256_per_camera_rgb_u8'][cam] for cam in cameras}, (
        f'the JPEG decoder (cv2 {cv2.__version__}) gives other pixels than {checks["decoder"]}'
    )
    idx = fx.npz['input:demo:images_rgb_u8:sample_idx']
    np.testing.assert_array_equal(rgb.reshape(-1)[idx], fx.npz['input:demo:images_rgb_u8:sample_val'])


def test_synthetic_images_load_as_b_g_r(syn_rgb, syn_ours):
    """The loader yields B, G, R: the rule's R, G, B images reversed along the channels."""
    np.testing.assert_array_equal(syn_ours['loaded'], syn_rgb[:, ::-1].transpose(0, 2, 3, 1))


# ----------------------------------------------------------------------------- uint8 resize
def _ours_u8(ours: dict) -> np.ndarray:
    """Our resized image as the fixture stores it: [N, B G R, H', W'] uint8."""
    return np.ascontiguousarray(ours['img'].transpose(0, 3, 1, 2))


def _check_resized(fx: Fixture, case: str, u8: np.ndarray) -> None:
    key = f'output:{case}:resized_u8'
    assert u8.shape == tuple(fx.npz[f'{key}:shape']), f'{case}: resized shape {u8.shape}'
    flat = u8.reshape(-1)
    np.testing.assert_array_equal(
        flat[fx.npz[f'{key}:subset_idx']], fx.npz[f'{key}:subset_val'], f'{case} subset'
    )
    wide = u8.astype(np.int64)
    np.testing.assert_array_equal(
        wide.sum((2, 3)), fx.npz[f'{key}:cam_channel_sum'], f'{case} cam/channel sums'
    )
    np.testing.assert_array_equal(wide.sum(3), fx.npz[f'{key}:row_sum'], f'{case} row sums')
    np.testing.assert_array_equal(wide.sum(2), fx.npz[f'{key}:col_sum'], f'{case} column sums')
    np.testing.assert_array_equal(
        flat[fx.npz[f'{key}:tie_idx']], fx.npz[f'{key}:tie_val'], f'{case} tie pixels'
    )


@pytest.mark.parametrize('case', CASES)
def test_resize_is_the_releases_uint8_bit_for_bit(fx, case, request):
    """Crop + antialiased bilinear in float32 + round half to even: every pixel equals the release's
    (torch CPU float32 ``F.interpolate`` decides the edge ties as the release does)."""
    u8 = _ours_u8(_case(request, case))
    _check_resized(fx, case, u8)
    assert _sha256(u8) == fx.sidecar['checks'][case]['sha256_resized_u8'], f'{case}: resized uint8 sha256'


@pytest.mark.parametrize('case', CASES)
def test_interior_ties_round_half_to_even(fx, case, request):
    """At the interior exact .5 ties (exact in float32) the value is the even neighbour: a resize that
    rounds half up (torchvision v2's uint8 kernel) or truncates fails here."""
    key = f'output:{case}:resized_u8'
    interior = ~fx.npz[f'{key}:tie_is_edge']
    twice = fx.npz[f'{key}:tie_twice_exact'][interior]
    assert (twice % 2 == 1).all(), f'{case}: tie_twice_exact must be odd (k + 1/2)'
    low = (twice - 1) // 2
    even = np.where(low % 2 == 0, low, low + 1)
    ours = _ours_u8(_case(request, case)).reshape(-1)[fx.npz[f'{key}:tie_idx'][interior]]
    np.testing.assert_array_equal(ours, even)
    # the edge ties where float32 rounding departs from exact rounding are the listed ones
    edge_idx = fx.npz[f'{key}:tie_idx'][~interior]
    edge_twice = fx.npz[f'{key}:tie_twice_exact'][~interior]
    low = (edge_twice - 1) // 2
    exact = np.where(low % 2 == 0, low, low + 1)
    flipped = np.sort(edge_idx[_ours_u8(_case(request, case)).reshape(-1)[edge_idx] != exact])
    np.testing.assert_array_equal(flipped, np.sort(fx.npz[f'{key}:release_vs_exact_mismatch_idx']))
    assert len(flipped) == fx.sidecar['checks'][case]['resize_uint8_mismatch_float32_vs_exact_rational']


@pytest.mark.parametrize('case', CASES)
def test_float64_resize_differs_only_at_the_listed_edge_ties(fx, case, request):
    """The same crop and antialiased resize evaluated in float64: off by at most 1, and only at edge
    pixels the fixture lists as exact ties (FIXTURES.md, tolerances)."""
    ours = _case(request, case)
    key = f'output:{case}:resized_u8'
    src = ours['loaded']
    out = []
    for i, params in enumerate(ours['img_aug_params']):
        box = crop_with_zero_fill(src[i].astype(np.float64), *params['box'])
        y = resize_antialiased(box, tuple(ours['img'].shape[1:3]))  # float64 in, float64 out
        out.append(np.clip(np.round(y), 0, 255).astype(np.uint8))
    u8_64 = np.ascontiguousarray(np.stack(out).transpose(0, 3, 1, 2))
    u8_32 = _ours_u8(ours)
    diff = u8_64.astype(np.int64) - u8_32.astype(np.int64)
    where = np.flatnonzero(diff)
    edge_ties = fx.npz[f'{key}:tie_idx'][fx.npz[f'{key}:tie_is_edge']]
    assert np.isin(where, edge_ties).all(), f'{case}: float64 resize differs away from the edge ties'
    assert np.abs(diff).max(initial=0) <= 1
    assert len(where) <= fx.sidecar['checks'][case]['exact_ties_edge']


# ----------------------------------------------------------------------------- network input
def _check_img(fx: Fixture, case: str, img: np.ndarray, *, exact: bool, atol: float = 0.0) -> None:
    key = f'output:{case}:img'
    assert img.shape == tuple(fx.npz[f'{key}:shape']), f'{case}: network input shape {img.shape}'
    ours = img.astype(np.float64)
    ref = fx.npz[f'{key}:subset_val']
    got = ours.reshape(-1)[fx.npz[f'{key}:subset_idx']]
    if exact:
        np.testing.assert_array_equal(got, ref, f'{case}: network input subset')
    else:
        np.testing.assert_allclose(got, ref, rtol=0, atol=atol, err_msg=f'{case}: network input subset')
    abs_sum = float(fx.npz[f'{key}:abs_sum'])
    # float64 sums of the same values in another order: 1e-12 of the absolute sum (plus the
    # element tolerance times the count for the float64 variant)
    tol = 1e-12 * abs_sum + atol * ours.size
    assert abs(np.abs(ours).sum() - abs_sum) <= tol, f'{case}: abs sum'
    assert abs(ours.sum() - float(fx.npz[f'{key}:total_sum'])) <= tol, f'{case}: total sum'
    np.testing.assert_allclose(ours.sum((0, 2, 3)), fx.npz[f'{key}:channel_sum'], rtol=0, atol=tol)
    np.testing.assert_allclose(ours.sum((2, 3)), fx.npz[f'{key}:cam_channel_sum'], rtol=0, atol=tol)


@pytest.mark.parametrize('case', CASES)
def test_network_input_is_the_releases_float32_bit_for_bit(fx, case, request):
    """B, G, R channels, (x - mean) / std in float32 with the release's mean / std, no flip: the float32
    bytes equal the release's."""
    img = _case(request, case)['net_input']
    assert img.dtype == torch.float32
    img = img.numpy()
    _check_img(fx, case, img, exact=True)
    assert _sha256(img) == fx.sidecar['checks'][case]['sha256_img_float32'], f'{case}: network input sha256'


@pytest.mark.parametrize('case', CASES)
def test_network_input_float64_within_the_stated_float32_error(fx, case, request, paper_cfg):
    """The config's mean / std applied in float64 to our uint8: within the sidecar's float32-vs-float64
    error where the uint8 agrees (here everywhere), max |diff| / max |ref|.

    The fixture's float64 run held mean / std as float32 values (its stated error is reproduced
    exactly that way, and 1.2x larger with float64 constants), so the constants are rounded to
    float32 here too; the float32 test above checks them bit for bit.
    """
    ours = _case(request, case)
    cfg = paper_cfg.model.data_preprocessor
    assert not cfg.get('bgr_to_rgb', False) and not cfg.get('rgb_to_bgr', False)
    mean = np.asarray(cfg['mean'], np.float32).astype(np.float64)[None, :, None, None]
    std = np.asarray(cfg['std'], np.float32).astype(np.float64)[None, :, None, None]
    img64 = (_ours_u8(ours).astype(np.float64) - mean) / std
    stated = fx.sidecar['float32_vs_float64_max_rel_err'][f'{case}:img_same_uint8']
    atol = stated * float(np.abs(img64).max()) * (1 + 1e-9)
    _check_img(fx, case, img64, exact=False, atol=atol)


# ----------------------------------------------------------------------------- geometry
@pytest.mark.parametrize('case', CASES)
def test_intrinsics_are_m_times_k_without_half_pixel_correction(fx, case, request):
    ours = _case(request, case)
    k_post = ours['img_aug_mat'] @ ours['cam2img']  # (N, 4, 4) float64
    ref4 = fx.npz[f'output:{case}:cam2img_post_4x4']
    ref3 = fx.npz[f'output:{case}:cam2img_post_3x3']
    np.testing.assert_allclose(k_post, ref4, rtol=1e-12, atol=1e-12 * np.abs(ref4).max())
    np.testing.assert_allclose(k_post[:, :3, :3], ref3, rtol=1e-12, atol=1e-12 * np.abs(ref3).max())
    m = fx.npz['output:resize_matrix_4x4']
    for aug in ours['img_aug_mat']:
        np.testing.assert_allclose(aug, m, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize('case', CASES)
def test_crop_keeps_the_releases_box(fx, case, request):
    """scale = fit of the output in the image; the crop box's top / left / size and the scale factors."""
    scale, crop_h, crop_w, offs_h, offs_w, sy, sx = (float(v) for v in fx.npz['output:crop_params'])
    side = fx.sidecar['crop_params']
    assert (scale, crop_h, crop_w, offs_h, offs_w, sy, sx) == tuple(
        float(side[k]) for k in ('scale', 'crop_h', 'crop_w', 'offs_h', 'offs_w', 'sy', 'sx')
    )
    out_h, out_w = fx.sidecar['config']['ScaleAndCropImages']['size']
    ours = _case(request, case)
    assert tuple(ours['img_shape']) == (out_h, out_w)
    for params in ours['img_aug_params']:
        top, left, bh, bw = params['box']
        assert (top, left, bh, bw) == (offs_h, offs_w, crop_h, crop_w)
        assert 1.0 / params['scale'] == pytest.approx(scale, rel=1e-12)
        assert (out_h / bh, out_w / bw) == pytest.approx((sy, sx), rel=1e-12)
        assert params['flip'] is False and params['rotate'] == 0.0


@pytest.mark.parametrize('case', CASES)
def test_padding_to_the_divisor(fx, case, request):
    ours = _case(request, case)
    pad = fx.sidecar['config']['PadImages']
    assert ours['preprocessor'].pad_size_divisor == pad['divisor']
    assert ours['preprocessor'].pad_value == pad['value'] and pad['mode'] == 'constant'
    padded = tuple(fx.npz['output:padded_shape'])
    assert tuple(ours['net_input'].shape) == padded, f'{case}: padded input {tuple(ours["net_input"].shape)}'
    h, w = ours['img_shape']
    ph, pw = ours['sample'].metainfo['pad_shape'][:2]
    np.testing.assert_array_equal([0, pw - w, 0, ph - h], fx.npz['output:padding_lrtb'])


def test_padding_is_right_and_bottom_with_zero_after_normalisation(fx, paper_cfg):
    """An input that is not a multiple of the divisor: the release pads right and bottom with the
    value 0 in normalised units (not the mean colour)."""
    pad = fx.sidecar['config']['PadImages']
    divisor, value = int(pad['divisor']), float(pad['value'])
    preprocessor = MODELS.build(paper_cfg.model.data_preprocessor)
    n, h, w = 2, divisor * 3 - 5, divisor * 4 - 7
    img = torch.full((n, 3, h, w), 77, dtype=torch.uint8)
    out = preprocessor(dict(inputs=dict(img=[img]), data_samples=[Det3DDataSample()]))['inputs']['imgs'][0]
    assert tuple(out.shape) == (n, 3, divisor * 3, divisor * 4)
    mean = torch.tensor(paper_cfg.model.data_preprocessor['mean']).view(3, 1, 1)
    std = torch.tensor(paper_cfg.model.data_preprocessor['std']).view(3, 1, 1)
    torch.testing.assert_close(out[:, :, :h, :w], ((77 - mean) / std).expand(n, 3, h, w), rtol=0, atol=0)
    assert (out[:, :, h:] == value).all() and (out[:, :, :, w:] == value).all()
