"""sliding_window_attention against dense attention with the band mask |i - j| <= window // 2."""

from __future__ import annotations

import pytest
import torch

from lags.ops import sliding_window_attention

F64 = torch.float64


def dense_band_attention(q, k, v, window):
    length = q.shape[2]
    pos = torch.arange(length)
    allowed = (pos[:, None] - pos[None, :]).abs() <= window // 2
    scores = q @ k.transpose(-1, -2) / q.shape[-1] ** 0.5
    return torch.softmax(scores.masked_fill(~allowed, float('-inf')), -1) @ v


def qkv(shape, seed, dtype=F64):
    gen = torch.Generator().manual_seed(seed)
    return [torch.randn(shape, generator=gen, dtype=dtype) for _ in range(3)]


@pytest.mark.parametrize(
    'length, window, block_size',
    [(1, 4, None), (5, 8, None), (7, 7, None), (37, 4, None), (37, 5, None), (64, 16, None),
     (50, 9, 4), (50, 1, None), (23, 6, 23)],
)  # fmt: skip
def test_equals_dense_band_attention(length, window, block_size):
    q, k, v = qkv((2, 3, length, 4), seed=length * 31 + window)
    out = sliding_window_attention(q, k, v, window, block_size=block_size)
    assert out.shape == q.shape
    torch.testing.assert_close(out, dense_band_attention(q, k, v, window), rtol=1e-12, atol=1e-12)


def test_band_is_exact():
    # Changing a key/value just outside the band leaves the query unchanged; just inside, not.
    q, k, v = qkv((1, 1, 40, 3), seed=1)
    window, i = 6, 20
    base = sliding_window_attention(q, k, v, window)[0, 0, i]
    for j, changes in ((i + 3, True), (i - 3, True), (i + 4, False), (i - 4, False)):
        k2, v2 = k.clone(), v.clone()
        k2[0, 0, j] += 5.0
        v2[0, 0, j] += 5.0
        moved = not torch.allclose(sliding_window_attention(q, k2, v2, window)[0, 0, i], base)
        assert moved == changes, (j, changes)


@pytest.mark.parametrize('length, window', [(30, 7), (6, 10)])
def test_gradients_match_dense(length, window):
    leaves = [t.requires_grad_() for t in qkv((1, 2, length, 3), seed=7)]
    weight = torch.randn(1, 2, length, 3, generator=torch.Generator().manual_seed(8), dtype=F64)
    ours = torch.autograd.grad((sliding_window_attention(*leaves, window) * weight).sum(), leaves)
    ref = torch.autograd.grad((dense_band_attention(*leaves, window) * weight).sum(), leaves)
    for a, b in zip(ours, ref):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


def test_float32_close_to_float64():
    q, k, v = qkv((1, 2, 300, 8), seed=9)
    out32 = sliding_window_attention(q.float(), k.float(), v.float(), 32)
    torch.testing.assert_close(out32.double(), dense_band_attention(q, k, v, 32), rtol=1e-4, atol=1e-5)


def test_bad_input_raises():
    q, k, v = qkv((1, 2, 10, 4), seed=10)
    with pytest.raises(ValueError, match='same'):
        sliding_window_attention(q, k[:, :, :5], v, 4)
    with pytest.raises(ValueError, match=r'\(B, H, L, D\)'):
        sliding_window_attention(q[0], k[0], v[0], 4)
    with pytest.raises(ValueError, match='window'):
        sliding_window_attention(q, k, v, 0)


@pytest.mark.parametrize('dtype', [torch.int64, torch.int32, torch.bool])
def test_integer_inputs_raise_naming_the_dtype(dtype):
    q = torch.ones(1, 2, 5, 4, dtype=dtype)
    with pytest.raises(
        TypeError, match=f'floating-point tensors of one dtype, got {dtype}, {dtype}, {dtype}'
    ):
        sliding_window_attention(q, q, q, 3)


def test_mixed_dtypes_raise_naming_them():
    q, k, v = qkv((1, 2, 5, 4), seed=11)
    with pytest.raises(TypeError, match='torch.float64, torch.float32, torch.float64'):
        sliding_window_attention(q, k.float(), v, 3)


@pytest.mark.parametrize('length', [5, 0])
def test_empty_feature_dim_raises_naming_the_shape(length):
    q = torch.ones(1, 2, length, 0)
    with pytest.raises(
        ValueError, match=rf'feature dim D .* must be >= 1 .* got shape \(1, 2, {length}, 0\)'
    ):
        sliding_window_attention(q, q, q, 3)


def test_no_heads_or_batch_give_an_empty_result():
    for shape in ((1, 0, 5, 3), (0, 2, 5, 3)):
        q = torch.ones(shape)
        assert sliding_window_attention(q, q, q, 3).shape == shape
