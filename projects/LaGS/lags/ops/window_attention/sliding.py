"""Exact centred sliding-window self-attention over a serialized sequence (the paper's WSA).

Query i attends to the keys j with ``|i - j| <= window // 2`` (paper sec. III-C: "overlapping
windows of size w, centered at each position i ... restricted to local neighborhoods via masking").
Neither PyTorch nor mmcv has a banded attention, and a dense (L, L) mask is quadratic in L, so the
band is computed blockwise: the queries are cut into blocks of ``block_size`` consecutive positions
and each block attends, through :func:`torch.nn.functional.scaled_dot_product_attention`, to the key
span that covers the band of all its queries (``block_size + 2 * (window // 2)`` keys), with an
exact boolean mask. Every tensor is O(L * (block_size + window)), i.e. linear in L for a fixed
window; SDPA picks its fused kernel where one exists (CPU flash attention in float32, the
memory-efficient CUDA kernel) and its math path elsewhere (float64).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from .checks import check_band_attention_inputs
from .flex import flex_window_attention

__all__ = ['FLEX_DTYPES', 'sliding_window_attention']

#: Dtypes whose CUDA attention runs through flex_attention.
FLEX_DTYPES = (torch.float16, torch.bfloat16, torch.float32)


def _band_mask(length: int, padded: int, block: int, half: int, span: int, device) -> Tensor:
    """(num_blocks, 1, block, span) bool: True where query may attend to key."""
    num_blocks = padded // block
    pos_q = torch.arange(padded, device=device).view(num_blocks, block, 1)
    pos_k = (torch.arange(num_blocks, device=device) * block - half).view(num_blocks, 1, 1) + torch.arange(
        span, device=device
    ).view(1, 1, span)
    in_band = (pos_k - pos_q).abs() <= half
    key_exists = (pos_k >= 0) & (pos_k < length)
    # Padded query rows (beyond L) are discarded; letting them see the zero-padded keys keeps
    # every softmax row non-empty (no NaN, also not in the backward).
    return (in_band & (key_exists | (pos_q >= length))).unsqueeze(1)


def _spans(x: Tensor, half: int, padded: int, block: int, span: int) -> Tensor:
    """(B, H, L, D) -> (B * num_blocks, H, span, D): the key span of each query block."""
    bsz, heads, length, dim = x.shape
    x = F.pad(x, (0, 0, half, padded - length + half))
    windows = x.unfold(2, span, block)  # (B, H, num_blocks, D, span), a view
    return windows.permute(0, 2, 1, 4, 3).reshape(-1, heads, span, dim)


def sliding_window_attention(
    q: Tensor, k: Tensor, v: Tensor, window: int, *, block_size: int | None = None
) -> Tensor:
    """Softmax attention restricted to the centred band ``|i - j| <= window // 2``.

    Args:
        q: (B, H, L, D) queries.
        k: (B, H, L, D) keys.
        v: (B, H, L, D) values.
        window: band width; each query sees ``2 * (window // 2) + 1`` positions (fewer at the ends
            of the sequence). Sequences shorter than the window are legal.
        block_size: queries per block (default ``window``); a smaller block wastes fewer masked
            scores per block at the cost of more, smaller blocks. Results do not depend on it.

    Returns:
        (B, H, L, D): ``softmax(q k^T * D**-0.5 + band mask) v`` for every query.

    Raises:
        ValueError: a tensor that is not (B, H, L, D), shapes that differ, D == 0, or a bad
            ``window`` / ``block_size`` (the message names the shapes or value).
        TypeError: q, k, v not floating point or of different dtypes (the message names them).
    """
    check_band_attention_inputs('sliding_window_attention', q, k, v, window, block_size)
    bsz, heads, length, dim = q.shape
    if length == 0 or heads == 0:  # nothing to attend (the blocked views below need L, H >= 1)
        return q.new_zeros(q.shape)
    if q.is_cuda and q.dtype in FLEX_DTYPES:
        # On CUDA the band goes through PyTorch's flex_attention with a block mask (fused, no masked
        # spans materialised); block_size is this function's query blocking and does not apply.
        return flex_window_attention(q, k, v, window)
    half = window // 2
    block = min(block_size or window, length)
    num_blocks = math.ceil(length / block)
    padded = num_blocks * block
    span = block + 2 * half

    q_blocks = F.pad(q, (0, 0, 0, padded - length)).view(bsz, heads, num_blocks, block, dim)
    q_blocks = q_blocks.transpose(1, 2).reshape(bsz * num_blocks, heads, block, dim)
    mask = _band_mask(length, padded, block, half, span, q.device)
    mask = mask.expand(bsz, -1, -1, -1, -1).reshape(bsz * num_blocks, 1, block, span)
    out = F.scaled_dot_product_attention(
        q_blocks, _spans(k, half, padded, block, span), _spans(v, half, padded, block, span), attn_mask=mask
    )
    out = out.view(bsz, num_blocks, heads, block, dim).transpose(1, 2).reshape(bsz, heads, padded, dim)
    return out[:, :, :length]
