"""lags.ops.msda: mmcv's multi-scale deformable attention with a PyTorch fallback on CUDA."""

from __future__ import annotations

import warnings

import pytest
import torch

from lags.ops import msda
from tests.conftest import device_params

SHAPES = ((6, 8), (3, 4), (2, 1))  # (h, w) of three levels


def _inputs(dtype=torch.float64, device='cpu', bsz=2, queries=5, heads=2, dim=4, points=3, seed=0):
    gen = torch.Generator().manual_seed(seed)
    shapes = torch.tensor(SHAPES, dtype=torch.int64)
    keys = int((shapes[:, 0] * shapes[:, 1]).sum())
    value = torch.randn(bsz, keys, heads, dim, generator=gen, dtype=dtype)
    # Some locations outside [0, 1]: zero padding must match as well.
    locations = (
        torch.rand(bsz, queries, heads, len(SHAPES), points, 2, generator=gen, dtype=dtype) * 1.4 - 0.2
    )
    weights = torch.rand(bsz, queries, heads, len(SHAPES), points, generator=gen, dtype=dtype)
    return tuple(t.to(device) for t in (value, shapes, locations, weights))


def test_torch_path_matches_mmcv_pytorch_path():
    from mmcv.ops.multi_scale_deform_attn import multi_scale_deformable_attn_pytorch

    args = _inputs()
    ours = msda.multi_scale_deformable_attn_torch(*args)
    assert ours.shape == (2, 5, 2 * 4)
    torch.testing.assert_close(ours, multi_scale_deformable_attn_pytorch(*args), rtol=1e-12, atol=1e-12)


def test_dispatch_on_cpu_is_mmcv_pytorch_path_and_silent():
    from mmcv.ops.multi_scale_deform_attn import multi_scale_deformable_attn_pytorch

    args = _inputs()
    with warnings.catch_warnings():
        warnings.simplefilter('error')  # CPU tensors never warn
        out = msda.multi_scale_deformable_attn(*args)
    torch.testing.assert_close(out, multi_scale_deformable_attn_pytorch(*args), rtol=0, atol=0)


def test_dispatching_function_has_mmcv_kernel_signature():
    value, shapes, locations, weights = _inputs()
    start = torch.tensor([0, 48, 60])
    out = msda._DispatchingMSDAFunction.apply(value, shapes, start, locations, weights, 64)
    torch.testing.assert_close(out, msda.multi_scale_deformable_attn_torch(value, shapes, locations, weights))


def test_fallback_warns_once(monkeypatch):
    monkeypatch.setattr(msda, '_warned', False)
    with pytest.warns(RuntimeWarning, match='built without its CUDA ops') as record:
        msda._warn_fallback_once()
        msda._warn_fallback_once()
    assert len([w for w in record if issubclass(w.category, RuntimeWarning)]) == 1


def test_install_is_a_no_op_without_gpu_or_with_kernel(monkeypatch):
    from mmcv.ops import multi_scale_deform_attn as mmcv_msda

    original = mmcv_msda.MultiScaleDeformableAttnFunction
    monkeypatch.setattr(torch.cuda, 'is_available', lambda: False)
    assert msda.install_msda_fallback() is False
    monkeypatch.setattr(torch.cuda, 'is_available', lambda: True)
    monkeypatch.setitem(msda._kernel_state, 'cuda', True)
    assert msda.install_msda_fallback() is False
    assert mmcv_msda.MultiScaleDeformableAttnFunction is original


def test_install_points_mmcv_at_the_dispatcher_when_kernel_missing(monkeypatch):
    from mmcv.ops import multi_scale_deform_attn as mmcv_msda

    monkeypatch.setattr(
        mmcv_msda, 'MultiScaleDeformableAttnFunction', mmcv_msda.MultiScaleDeformableAttnFunction
    )
    monkeypatch.setattr(torch.cuda, 'is_available', lambda: True)
    monkeypatch.setitem(msda._kernel_state, 'cuda', False)
    assert msda.install_msda_fallback() is True
    assert mmcv_msda.MultiScaleDeformableAttnFunction is msda._DispatchingMSDAFunction
    assert msda.install_msda_fallback() is True  # idempotent


@pytest.mark.parametrize(
    'mutate, match',
    [
        (lambda a: (a[0][0], *a[1:]), r'value \(B, S, H, D\)'),
        (lambda a: (a[0], a[1][:, :1], *a[2:]), r'spatial_shapes must be \(L, 2\)'),
        (lambda a: (a[0][:, :-1], *a[1:]), 'keys but the levels'),
    ],
)
def test_bad_shapes_are_named(mutate, match):
    with pytest.raises(ValueError, match=match):
        msda.multi_scale_deformable_attn(*mutate(_inputs()))


@pytest.mark.parametrize('device', device_params(cpu=False))
def test_cuda_matches_cpu_with_or_without_kernel(device):
    """On a GPU: the kernel (or the fallback where mmcv lacks CUDA ops) equals the CPU result."""
    cpu_args = _inputs(dtype=torch.float32)
    expected = msda.multi_scale_deformable_attn(*cpu_args)
    with warnings.catch_warnings():
        warnings.simplefilter('ignore', RuntimeWarning)
        got = msda.multi_scale_deformable_attn(*(t.to(device) for t in cpu_args))
    torch.testing.assert_close(got.cpu(), expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize('device', device_params(cpu=False))
def test_mmcv_module_runs_on_cuda_after_install(device):
    from mmcv.ops import MultiScaleDeformableAttention

    msda.install_msda_fallback()
    torch.manual_seed(0)
    attn = MultiScaleDeformableAttention(
        embed_dims=16, num_heads=2, num_levels=len(SHAPES), num_points=3, batch_first=True
    ).eval()
    shapes = torch.tensor(SHAPES)
    keys = int((shapes[:, 0] * shapes[:, 1]).sum())
    query, value = torch.randn(2, 7, 16), torch.randn(2, keys, 16)
    ref = torch.rand(2, 7, len(SHAPES), 2)
    start = torch.cat((shapes.new_zeros(1), (shapes[:, 0] * shapes[:, 1]).cumsum(0)[:-1]))
    kwargs = dict(value=value, reference_points=ref, spatial_shapes=shapes, level_start_index=start)
    expected = attn(query, **kwargs)
    with warnings.catch_warnings():
        warnings.simplefilter('ignore', RuntimeWarning)
        got = attn.to(device)(query.to(device), **{k: v.to(device) for k, v in kwargs.items()})
    torch.testing.assert_close(got.cpu(), expected, rtol=1e-5, atol=1e-5)
