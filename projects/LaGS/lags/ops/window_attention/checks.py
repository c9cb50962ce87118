"""The input check shared by the band (centred sliding-window) attentions of this package."""

from __future__ import annotations

from torch import Tensor

__all__ = ['check_band_attention_inputs']


def check_band_attention_inputs(
    op: str, q: Tensor, k: Tensor, v: Tensor, window: int, block_size: int | None
) -> None:
    """The input checks of the band attentions (``sliding_window_attention``, ``flex_window_attention``):
    raises the errors their docstrings list, each message prefixed with ``op``."""
    for name, t in (('q', q), ('k', k), ('v', v)):
        if not isinstance(t, Tensor) or t.dim() != 4:
            shape = tuple(t.shape) if isinstance(t, Tensor) else type(t).__name__
            raise ValueError(f'{op}: {name} must be a (B, H, L, D) tensor, got {shape}')
    if k.shape != q.shape or v.shape != q.shape:
        raise ValueError(
            f'{op}: q, k and v must have the same (B, H, L, D) shape, got '
            f'{tuple(q.shape)}, {tuple(k.shape)}, {tuple(v.shape)}'
        )
    dtypes = (q.dtype, k.dtype, v.dtype)
    if not all(d.is_floating_point for d in dtypes) or len(set(dtypes)) != 1:
        raise TypeError(
            f'{op}: q, k and v must be floating-point tensors of one dtype, got '
            f'{q.dtype}, {k.dtype}, {v.dtype}'
        )
    if q.shape[-1] == 0:
        raise ValueError(
            f'{op}: the feature dim D of q, k, v (B, H, L, D) must be >= 1 (the '
            f'scores are scaled by D**-0.5), got shape {tuple(q.shape)}'
        )
    if isinstance(window, bool) or not isinstance(window, int) or window < 1:
        raise ValueError(f'{op}: window must be a positive int, got {window!r}')
    if block_size is not None and (
        isinstance(block_size, bool) or not isinstance(block_size, int) or block_size < 1
    ):
        raise ValueError(f'{op}: block_size must be a positive int, got {block_size!r}')
