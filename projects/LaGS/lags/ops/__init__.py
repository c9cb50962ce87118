"""Public functional ops (fixed signatures, see docs/ops.md)."""

from .gaussian_splat import gaussian_splat
from .serialize import serialize
from .sliding_window_attention import sliding_window_attention

__all__ = ['gaussian_splat', 'serialize', 'sliding_window_attention']
