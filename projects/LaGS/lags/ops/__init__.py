"""Public functional ops (fixed signatures, see docs/ops.md)."""

from .gaussian_splat import gaussian_splat
from .serialize import serialize
from .window_attention import flex_window_attention, sliding_window_attention

__all__ = ['gaussian_splat', 'serialize', 'sliding_window_attention']
from .msda import install_msda_fallback, multi_scale_deformable_attn

__all__ += ['flex_window_attention', 'install_msda_fallback', 'multi_scale_deformable_attn']
