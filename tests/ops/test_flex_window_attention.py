"""lags.ops.window_attention.flex: the flex_attention (block mask) path of the sliding-window attention.

The block-mask construction and the eager result run on CPU; the compiled kernel needs CUDA.
"""

from __future__ import annotations

import warnings

import pytest
import torch

from lags.ops import sliding_window_attention
from lags.ops.window_attention import band_mask_mod, flex_window_attention, window_block_mask
from tests.conftest import device_params


def _qkv(bsz, heads, length, dim, dtype=torch.float64, device='cpu', seed=0):
    gen = torch.Generator().manual_seed(seed)
    return tuple(
        torch.randn(bsz, heads, length, dim, generator=gen, dtype=dtype).to(device) for _ in range(3)
    )


def _eager(*args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter('ignore', UserWarning)  # eager flex_attention says it is unfused
        return flex_window_attention(*args, **kwargs)


@pytest.mark.parametrize('window', [1, 4, 5])
def test_mask_mod_is_the_centred_band(window):
    idx = torch.arange(12)
    mask = band_mask_mod(window)(0, 0, idx.view(-1, 1), idx.view(1, -1))
    expected = (idx.view(-1, 1) - idx.view(1, -1)).abs() <= window // 2
    assert torch.equal(mask, expected)


@pytest.mark.parametrize('length, window, block', [(100, 9, 16), (64, 33, 16), (10, 3, 128)])
def test_block_mask_keeps_exactly_the_tiles_the_band_touches(length, window, block):
    mask = window_block_mask(length, window, block, 'cpu')
    tiles = -(-length // block)
    dense = mask.to_dense()[0, 0, :tiles, :tiles].bool()  # (query tiles, key tiles): any score kept
    pos = torch.arange(tiles * block)
    band = ((pos.view(-1, 1) - pos.view(1, -1)).abs() <= window // 2) & (pos.view(1, -1) < length)
    band &= pos.view(-1, 1) < length
    expected = band.view(tiles, block, tiles, block).any(dim=3).any(dim=1)
    assert torch.equal(dense, expected)
    # Tiles far from the diagonal are skipped: the mask is banded, not dense, for long sequences.
    if tiles > 2 * (window // 2 // block + 2):
        assert int(dense.sum()) < tiles * tiles


@pytest.mark.parametrize('length, window, dim', [(37, 5, 8), (70, 16, 20), (3, 7, 4), (1, 1, 16)])
def test_eager_matches_sliding_window_attention_on_cpu(length, window, dim):
    q, k, v = _qkv(2, 3, length, dim)
    out = _eager(q, k, v, window, block_size=16)
    assert out.shape == q.shape and out.dtype == q.dtype
    torch.testing.assert_close(out, sliding_window_attention(q, k, v, window), rtol=1e-12, atol=1e-12)


def test_empty_sequences_and_heads():
    for shape in ((1, 2, 0, 8), (1, 0, 5, 8)):
        q = torch.randn(shape)
        assert torch.equal(flex_window_attention(q, q, q, 3), torch.zeros(shape))


@pytest.mark.parametrize(
    'args, kwargs, error, match',
    [
        ((torch.zeros(2, 3, 4),) * 3 + (3,), {}, ValueError, r'q must be a \(B, H, L, D\) tensor'),
        (
            (torch.zeros(1, 1, 4, 2), torch.zeros(1, 1, 5, 2), torch.zeros(1, 1, 4, 2), 3),
            {},
            ValueError,
            'same',
        ),
        ((torch.zeros(1, 1, 4, 2, dtype=torch.int64),) * 3 + (3,), {}, TypeError, 'floating-point'),
        ((torch.zeros(1, 1, 4, 0),) * 3 + (3,), {}, ValueError, 'feature dim D'),
        ((torch.zeros(1, 1, 4, 2),) * 3 + (0,), {}, ValueError, 'window must be a positive int'),
        ((torch.zeros(1, 1, 4, 2),) * 3 + (3,), {'block_size': 0}, ValueError, 'block_size'),
    ],
)
def test_bad_inputs_are_named(args, kwargs, error, match):
    with pytest.raises(error, match=match):
        flex_window_attention(*args, **kwargs)


@pytest.mark.parametrize('device', device_params(cpu=False))
@pytest.mark.parametrize('length, window, dim', [(1000, 65, 32), (4099, 1024, 32), (300, 9, 20)])
def test_cuda_kernel_matches_blocked_sdpa(device, length, window, dim):
    q, k, v = _qkv(2, 4, length, dim, dtype=torch.float32, device=device)
    for t in (q, k, v):
        t.requires_grad_(True)
    out = flex_window_attention(q, k, v, window)
    ref_inputs = [t.detach().clone().requires_grad_(True) for t in (q, k, v)]
    ref = sliding_window_attention(*ref_inputs, window)
    torch.testing.assert_close(out, ref, rtol=1e-4, atol=1e-4)
    grad = torch.randn_like(out)
    out.backward(grad)
    ref.backward(grad)
    for got, want in zip((q, k, v), ref_inputs, strict=True):
        torch.testing.assert_close(got.grad, want.grad, rtol=1e-3, atol=1e-3)


@pytest.mark.parametrize('device', device_params(cpu=False))
def test_cuda_kernel_bf16(device):
    q, k, v = _qkv(1, 8, 2048, 32, dtype=torch.bfloat16, device=device)
    out = flex_window_attention(q, k, v, 256)
    ref = sliding_window_attention(q.float(), k.float(), v.float(), 256)
    assert out.dtype == torch.bfloat16
    torch.testing.assert_close(out.float(), ref, rtol=2e-2, atol=2e-2)
