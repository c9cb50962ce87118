"""Centred sliding-window self-attention through PyTorch's ``flex_attention`` (the CUDA path of WSA).

Same contract as :func:`lags.ops.sliding_window_attention`: query ``i`` attends to the keys ``j``
with ``|i - j| <= window // 2`` and the scores are scaled by ``D ** -0.5``. Instead of cutting the
sequence into blocks by hand, the band is described once as a ``mask_mod`` and turned into a
:class:`~torch.nn.attention.flex_attention.BlockMask` by ``create_block_mask``: tiles of
``block_size x block_size`` scores that lie wholly outside the band are skipped by the fused
(Triton) kernel, tiles wholly inside run unmasked, and only the tiles the band edge crosses
evaluate the mask. Work and memory are O(L * (window + block_size)).

On CUDA the kernel is ``torch.compile(flex_attention)`` (compiled once per shape and dtype).
Elsewhere ``flex_attention`` runs eagerly, which materialises the full ``(L, L)`` scores: correct,
but quadratic, so CPU callers should use :func:`lags.ops.sliding_window_attention` (the dispatch
picks this function only for CUDA tensors). The kernel's head dim is padded with zeros to a power
of two >= ``MIN_HEAD_DIM`` (it does not change a dot product) and sliced back afterwards.
"""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F
from torch import Tensor

from .checks import check_band_attention_inputs

__all__ = ['band_mask_mod', 'flex_window_attention', 'window_block_mask']

DEFAULT_BLOCK_SIZE = 128  # flex_attention's own default tile (queries and keys per tile)
MIN_HEAD_DIM = 16  # the smallest head dim the fused kernel is generated for
MASK_CACHE_SIZE = 32  # block masks kept per process: one per (L, window, block, device)


def band_mask_mod(window: int):
    """``mask_mod(b, h, q_idx, kv_idx) -> bool``: True where ``|q_idx - kv_idx| <= window // 2``."""
    half = window // 2

    def in_band(b, h, q_idx, kv_idx):
        return (q_idx - kv_idx).abs() <= half

    return in_band


@functools.lru_cache(maxsize=MASK_CACHE_SIZE)
def window_block_mask(length: int, window: int, block_size: int, device: str):
    """The :class:`BlockMask` of the centred band for a sequence of ``length`` (shared by every
    batch entry and head: ``B = H = None``). Cached; ``device`` is a string (``'cuda:0'``)."""
    from torch.nn.attention.flex_attention import create_block_mask

    return create_block_mask(
        band_mask_mod(window),
        B=None,
        H=None,
        Q_LEN=length,
        KV_LEN=length,
        device=device,
        BLOCK_SIZE=block_size,
    )


@functools.cache
def _compiled_flex_attention():
    from torch.nn.attention.flex_attention import flex_attention

    return torch.compile(flex_attention, dynamic=False)


def flex_window_attention(
    q: Tensor, k: Tensor, v: Tensor, window: int, *, block_size: int | None = None
) -> Tensor:
    """Softmax attention restricted to the centred band ``|i - j| <= window // 2``, via flex_attention.

    ``q, k, v`` (B, H, L, D), ``window``, the result (B, H, L, D) (in the dtype of ``q``) and the errors
    are those of :func:`lags.ops.sliding_window_attention`; ``block_size`` here is the tile edge of the
    block mask (default ``DEFAULT_BLOCK_SIZE``), and results do not depend on it.
    """
    check_band_attention_inputs('flex_window_attention', q, k, v, window, block_size)
    bsz, heads, length, dim = q.shape
    if length == 0 or heads == 0 or bsz == 0:
        return q.new_zeros(q.shape)
    block = block_size or DEFAULT_BLOCK_SIZE
    padded_dim = max(MIN_HEAD_DIM, 1 << (dim - 1).bit_length())
    if padded_dim != dim:
        pad = (0, padded_dim - dim)
        q, k, v = F.pad(q, pad), F.pad(k, pad), F.pad(v, pad)
    mask = window_block_mask(length, window, block, str(q.device))
    if q.is_cuda:
        attend = _compiled_flex_attention()
    else:
        from torch.nn.attention.flex_attention import flex_attention as attend
    out = attend(q.contiguous(), k.contiguous(), v.contiguous(), block_mask=mask, scale=dim**-0.5)
    return out[..., :dim]
