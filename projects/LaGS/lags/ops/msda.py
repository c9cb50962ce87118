"""Multi-scale deformable attention (MSDA) that works with or without mmcv's compiled CUDA kernel.

mmcv's :class:`mmcv.ops.MultiScaleDeformableAttention` sends every CUDA tensor to its compiled
kernel (``MultiScaleDeformableAttnFunction``). An mmcv built without CUDA ops (no ``nvcc`` when it
was compiled, as with the CPU wheel of ``make env``) then fails on a GPU with ``ms_deform_attn_impl_
forward: implementation for device cuda:0 not found``. This module keeps such a setup running:

* :func:`multi_scale_deformable_attn` takes the kernel where it exists and mmcv's PyTorch path
  (``multi_scale_deformable_attn_pytorch``: one ``grid_sample`` per level) elsewhere, warning once
  per process when CUDA tensors have to take the slow path. Where ``mmcv.ops`` itself cannot be
  imported (an mmcv without any ops), a PyTorch implementation of the same sum is used.
* :func:`install_msda_fallback` makes mmcv's own ``MultiScaleDeformableAttention`` (and so every
  mmdet / mmdet3d layer built on it) dispatch through :func:`multi_scale_deformable_attn`, so that
  its CUDA branch falls back instead of failing. It changes nothing where the kernel is compiled.

Tensor layout (mmcv's): ``value (B, S, H, D)`` with ``S = sum_l h_l * w_l`` keys of all levels
flattened level after level, row-major inside a level; ``spatial_shapes (L, 2)`` int64 ``(h, w)``;
``sampling_locations (B, Q, H, L, P, 2)`` normalised ``(x, y)`` in ``[0, 1]`` (0 = left/top edge of
the map, 1 = right/bottom edge; bilinear, zero outside); ``attention_weights (B, Q, H, L, P)``.
The output is ``(B, Q, H * D)``.
"""

from __future__ import annotations

import warnings

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = [
    'install_msda_fallback',
    'msda_cuda_kernel_available',
    'multi_scale_deformable_attn',
    'multi_scale_deformable_attn_torch',
]

FALLBACK_WARNING = (
    'mmcv was built without its CUDA ops (mmcv.ops.get_compiling_cuda_version() == "not available"): '
    'multi-scale deformable attention on CUDA tensors uses the PyTorch path '
    '(multi_scale_deformable_attn_pytorch), which is correct but slower and uses more memory. Rebuild '
    'mmcv with FORCE_CUDA=1 where nvcc exists (`make env` does) to get the kernel.'
)
_warned = False
_kernel_state: dict[str, bool] = {}


def _mmcv_msda():
    """mmcv's MSDA module, or None where ``mmcv.ops`` cannot be imported (no compiled ops at all)."""
    try:
        from mmcv.ops import multi_scale_deform_attn
    except (ImportError, OSError):
        return None
    return multi_scale_deform_attn


def msda_cuda_kernel_available() -> bool:
    """True where mmcv's compiled MSDA kernel can run CUDA tensors (ops built with CUDA, GPU present).

    Cached after the first call (the answer cannot change within a process).
    """
    if 'cuda' not in _kernel_state:
        available = False
        if torch.cuda.is_available() and _mmcv_msda() is not None:
            from mmcv.ops import get_compiling_cuda_version

            available = get_compiling_cuda_version() not in ('not available', '', None)
        _kernel_state['cuda'] = available
    return _kernel_state['cuda']


def _warn_fallback_once() -> None:
    global _warned
    if not _warned:
        _warned = True
        warnings.warn(FALLBACK_WARNING, RuntimeWarning, stacklevel=3)


def multi_scale_deformable_attn_torch(
    value: Tensor, spatial_shapes: Tensor, sampling_locations: Tensor, attention_weights: Tensor
) -> Tensor:
    """The MSDA sum in PyTorch ops only (no mmcv): used where ``mmcv.ops`` is not importable.

    Same contract as mmcv's ``multi_scale_deformable_attn_pytorch`` (see the module docstring for
    the shapes): each level is sampled with ``grid_sample(align_corners=False, padding_mode='zeros')``
    at ``2 * location - 1`` and the samples are summed with the attention weights.
    """
    bsz, _, heads, dim = value.shape
    _, queries, _, levels, points, _ = sampling_locations.shape
    sizes = [int(h) * int(w) for h, w in spatial_shapes.tolist()]
    grids = 2 * sampling_locations - 1  # grid_sample wants [-1, 1]
    per_level = []
    for level, (keys, (height, width)) in enumerate(
        zip(value.split(sizes, dim=1), spatial_shapes.tolist(), strict=True)
    ):
        # (B, h*w, H, D) -> (B*H, D, h, w)
        feature_map = keys.permute(0, 2, 3, 1).reshape(bsz * heads, dim, int(height), int(width))
        # (B, Q, H, P, 2) -> (B*H, Q, P, 2)
        grid = grids[:, :, :, level].transpose(1, 2).reshape(bsz * heads, queries, points, 2)
        per_level.append(
            F.grid_sample(feature_map, grid, mode='bilinear', padding_mode='zeros', align_corners=False)
        )
    samples = torch.stack(per_level, dim=-2).flatten(-2)  # (B*H, D, Q, L*P)
    weights = attention_weights.transpose(1, 2).reshape(bsz * heads, 1, queries, levels * points)
    out = (samples * weights).sum(-1).view(bsz, heads * dim, queries)
    return out.transpose(1, 2).contiguous()


def multi_scale_deformable_attn(
    value: Tensor,
    spatial_shapes: Tensor,
    sampling_locations: Tensor,
    attention_weights: Tensor,
    *,
    level_start_index: Tensor | None = None,
    im2col_step: int = 64,
) -> Tensor:
    """MSDA through mmcv's CUDA kernel where it exists, else through a PyTorch path (warned once).

    A drop-in for ``mmcv.ops.multi_scale_deform_attn.multi_scale_deformable_attn_pytorch`` (same
    positional arguments), that is fast on a GPU when mmcv has its CUDA ops.

    Args:
        value: ``(B, S, H, D)`` values, ``S = sum_l h_l * w_l``.
        spatial_shapes: ``(L, 2)`` int64 ``(h, w)`` of every level.
        sampling_locations: ``(B, Q, H, L, P, 2)`` normalised ``(x, y)``.
        attention_weights: ``(B, Q, H, L, P)``.
        level_start_index: ``(L,)`` int64 offset of each level in ``S`` (computed when None; only
            the CUDA kernel reads it).
        im2col_step: batch chunk of the CUDA kernel (mmcv's default); must divide ``B`` there.

    Returns:
        ``(B, Q, H * D)``.

    Raises:
        ValueError: shapes that do not fit each other (the message names them).
    """
    if value.dim() != 4 or sampling_locations.dim() != 6 or attention_weights.dim() != 5:
        raise ValueError(
            'multi_scale_deformable_attn: expected value (B, S, H, D), sampling_locations '
            f'(B, Q, H, L, P, 2), attention_weights (B, Q, H, L, P); got {tuple(value.shape)}, '
            f'{tuple(sampling_locations.shape)}, {tuple(attention_weights.shape)}'
        )
    if spatial_shapes.dim() != 2 or spatial_shapes.shape[1] != 2:
        raise ValueError(
            f'multi_scale_deformable_attn: spatial_shapes must be (L, 2), got {tuple(spatial_shapes.shape)}'
        )
    if int((spatial_shapes[:, 0] * spatial_shapes[:, 1]).sum()) != value.shape[1]:
        raise ValueError(
            f'multi_scale_deformable_attn: value has S = {value.shape[1]} keys but the levels '
            f'{spatial_shapes.tolist()} hold {int((spatial_shapes[:, 0] * spatial_shapes[:, 1]).sum())}'
        )
    if value.is_cuda and msda_cuda_kernel_available():
        from mmcv.ops.multi_scale_deform_attn import MultiScaleDeformableAttnFunction

        if level_start_index is None:
            sizes = spatial_shapes[:, 0] * spatial_shapes[:, 1]
            level_start_index = torch.cat((sizes.new_zeros(1), sizes.cumsum(0)[:-1]))
        return MultiScaleDeformableAttnFunction.apply(
            value, spatial_shapes, level_start_index, sampling_locations, attention_weights, im2col_step
        )
    if value.is_cuda:
        _warn_fallback_once()
    mmcv_msda = _mmcv_msda()
    if mmcv_msda is not None:
        return mmcv_msda.multi_scale_deformable_attn_pytorch(
            value, spatial_shapes, sampling_locations, attention_weights
        )
    return multi_scale_deformable_attn_torch(value, spatial_shapes, sampling_locations, attention_weights)


class _DispatchingMSDAFunction:
    """Stands in for mmcv's ``MultiScaleDeformableAttnFunction``: ``apply`` dispatches."""

    @staticmethod
    def apply(
        value: Tensor,
        spatial_shapes: Tensor,
        level_start_index: Tensor,
        sampling_locations: Tensor,
        attention_weights: Tensor,
        im2col_step: int,
    ) -> Tensor:
        return multi_scale_deformable_attn(
            value,
            spatial_shapes,
            sampling_locations,
            attention_weights,
            level_start_index=level_start_index,
            im2col_step=im2col_step,
        )


def install_msda_fallback() -> bool:
    """Make mmcv's ``MultiScaleDeformableAttention`` fall back instead of failing on CUDA tensors.

    Where CUDA is present but mmcv's MSDA kernel is not compiled, the name
    ``MultiScaleDeformableAttnFunction`` that the forward of mmcv's module calls is pointed at a
    dispatcher around :func:`multi_scale_deformable_attn`, so the module warns once and computes the
    same result with PyTorch ops. Parameters, state dicts and the CPU path are untouched. Idempotent.

    Returns:
        True if the fallback is (now) installed, False where nothing needed changing (the kernel
        exists, there is no GPU, or ``mmcv.ops`` is not importable).
    """
    mmcv_msda = _mmcv_msda()
    if mmcv_msda is None or not torch.cuda.is_available() or msda_cuda_kernel_available():
        return False
    mmcv_msda.MultiScaleDeformableAttnFunction = _DispatchingMSDAFunction
    return True
