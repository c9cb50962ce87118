"""Parity of CameraAwareDepthNet (converted ``depth_net.`` weights) with the official DepthNet fixture."""

from __future__ import annotations

import pytest
import torch
from mmdet3d.registry import MODELS

import lags  # noqa: F401  (registration)
from lags.models.view_transformers import depth_camera_params
from lags.release.depth_net import convert_depth_net
from tests.parity.official import EXPERIMENTS, Fixture, block_param_count, load_manifest, official_state

STAGE = 'depth_net'
#: (rtol, atol_scale) per dtype (FIXTURES.md: CNN stages ~1e-9 in float64; 1e-5 in float32).
TOLERANCES = {torch.float64: (1e-9, 1e-12), torch.float32: (1e-5, 1e-5)}
#: float32 only: the bound is at least this multiple of the fixture's own float32-vs-float64 error of
#: that output (``float32_vs_float64_max_rel_err``; the demo cameras' depth softmax reaches 1.66e-5
#: there, FIXTURES.md "Tolerances observed": raw camera values ~1e3 through BatchNorm1d in float32).
FP32_MARGIN = 1.5


def _build(fixture: Fixture) -> torch.nn.Module:
    cfg = fixture.sidecar['config']
    model = MODELS.build(
        dict(
            type='CameraAwareDepthNet',
            in_channels=cfg['in_channels'],
            mid_channels=cfg['hidden_channels'],
            context_channels=cfg['context_channels'],
            num_bins=cfg['depth_bins'],
            with_aspp=cfg['use_aspp'],
            aspp_kernel_sizes=cfg['aspp_kernels'],
            aspp_dilations=cfg['aspp_dilations'],
            aspp_dropout=cfg['aspp_dropout'],
        )
    )
    state = official_state(fixture.prefixes, seed=fixture.seed)
    model.load_state_dict(convert_depth_net(state), strict=True)
    return model.eval()


def _demo_camera_params(fixture: Fixture) -> torch.Tensor:
    return depth_camera_params(fixture.input('intrinsic_4x4'), fixture.input('extrinsic_cam_to_ego_4x4'))


def test_camera_vector_matches_fixture():
    fixture = Fixture(STAGE)
    fixture.check('cam_params_demo', _demo_camera_params(fixture), rtol=1e-12, atol_scale=1e-14)


def test_camera_vector_through_cam2img_and_augmentation():
    """The same vector from a 3x3 original intrinsic and a resize+crop ``img_aug_matrix`` (the
    pipeline's depth-scaled form: the translation in column 2, ``K' = img_aug_matrix @ K``)."""
    fixture = Fixture(STAGE)
    augmented = fixture.input('intrinsic_4x4')
    # Resize by 1/2, then crop 3 columns and 7 rows: u' = u / 2 - 3, v' = v / 2 - 7.
    scale, shift = 0.5, torch.tensor([-3.0, -7.0], dtype=torch.float64)
    aug = torch.eye(4, dtype=torch.float64).expand_as(augmented).clone()
    aug[..., 0, 0] = aug[..., 1, 1] = scale
    aug[..., :2, 2] = shift
    original = augmented[..., :3, :3].clone()
    original[..., :2, :] = augmented[..., :2, :3] / scale
    original[..., :2, 2] = (augmented[..., :2, 2] - shift) / scale
    ours = depth_camera_params(original, fixture.input('extrinsic_cam_to_ego_4x4'), aug)
    fixture.check('cam_params_demo', ours, rtol=1e-12, atol_scale=1e-12)


@pytest.mark.parametrize('dtype', [torch.float64, torch.float32], ids=['fp64', 'fp32'])
def test_depth_net_matches_fixture(dtype):
    fixture = Fixture(STAGE)
    rtol, atol_scale = TOLERANCES[dtype]
    model = _build(fixture).to(dtype)
    feats = fixture.input('x', dtype)
    cases = {
        'demo': _demo_camera_params(fixture).to(dtype),
        'random': fixture.input('cam_params_random', dtype),
    }
    observed = fixture.sidecar['float32_vs_float64_max_rel_err']

    def scale(name: str) -> float:
        return atol_scale if dtype == torch.float64 else max(atol_scale, FP32_MARGIN * observed[name])

    with torch.no_grad():
        for case, camera in cases.items():
            depth, context = model(feats, camera)
            assert depth.dtype == dtype and context.dtype == dtype
            fixture.check(f'depth_{case}', depth, rtol=rtol, atol_scale=scale(f'depth_{case}'))
            fixture.check(f'context_{case}', context, rtol=rtol, atol_scale=scale(f'context_{case}'))


def test_depth_net_param_count_matches_all_manifests():
    model = MODELS.build(dict(type='CameraAwareDepthNet', in_channels=256, num_bins=92))  # the paper's
    ours = sum(p.numel() for p in model.parameters())
    for name in EXPERIMENTS:
        manifest = load_manifest(name)
        assert ours == block_param_count(manifest, 'depth_net.') == 6_857_342, name
        converted = convert_depth_net(official_state(['depth_net.'], seed='B', manifest=manifest))
        model.load_state_dict(converted, strict=True)
