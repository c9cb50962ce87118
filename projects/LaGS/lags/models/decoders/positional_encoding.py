"""Sinusoidal encoding of normalised 3D points (query and Gaussian positional embeddings).

mmdet's ``coordinate_to_encoding`` handles only 2- or 4-dimensional coordinates; this is the same
transformer sine/cosine encoding for any number of axes (here x, y, z).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor


def sine_encoding(
    points01: Tensor,
    num_feats: int = 128,
    temperature: float = 10000.0,
    axis_order: Sequence[int] | None = None,
) -> Tensor:
    """Sine/cosine encoding of each coordinate.

    Args:
        points01: (..., D) coordinates normalised to [0, 1].
        num_feats: encoding channels per axis (even).
        temperature: wavelength base of the frequencies.
        axis_order: order in which the axes' encodings are concatenated (None: as given; the released
            LaGS model encodes (x, y, z) points as (y, x, z): ``(1, 0, 2)``).

    Returns:
        (..., D * num_feats): per axis, interleaved sin/cos of ``2 pi x / temperature**(2k / num_feats)``.
    """
    if num_feats % 2 != 0:
        raise ValueError(f'num_feats must be even, got {num_feats}')
    if axis_order is not None:
        points01 = points01[..., list(axis_order)]
    dtype = torch.promote_types(points01.dtype, torch.float32)
    k = torch.arange(num_feats // 2, dtype=dtype, device=points01.device)
    freqs = temperature ** (2.0 * k / num_feats)  # [F/2]
    angles = points01.to(dtype)[..., None] * (2.0 * math.pi) / freqs  # [..., D, F/2]
    enc = torch.stack([angles.sin(), angles.cos()], dim=-1)  # [..., D, F/2, 2]
    return enc.flatten(-3)
