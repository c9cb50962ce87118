"""Centred sliding-window (band) self-attention, the paper's WSA: query ``i`` attends to the keys ``j``
with ``|i - j| <= window // 2``.

- :func:`sliding_window_attention` (``sliding.py``): the public op; blockwise SDPA with an exact mask
  on every device, and on CUDA (fp16 / bf16 / fp32) the dispatch to :func:`flex_window_attention`;
- :func:`flex_window_attention` (``flex.py``): the same band through PyTorch's ``flex_attention`` with a
  cached block mask;
- :func:`check_band_attention_inputs` (``checks.py``): the input check both share.

The modules import downwards only (``sliding`` -> ``flex`` -> ``checks``).
"""

from .checks import check_band_attention_inputs
from .flex import band_mask_mod, flex_window_attention, window_block_mask
from .sliding import FLEX_DTYPES, sliding_window_attention

__all__ = [
    'FLEX_DTYPES',
    'band_mask_mod',
    'check_band_attention_inputs',
    'flex_window_attention',
    'sliding_window_attention',
    'window_block_mask',
]
