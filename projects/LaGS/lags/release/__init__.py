"""Conversion of the authors' released LaGS checkpoints (Lightning) to this package's state dicts.

Each block of the released model has one mapping module here (``depth_net.py``, ...), a function
``convert_<block>(state: Mapping[str, Tensor]) -> dict[str, Tensor]`` that takes the block's
released keys *without* the block prefix and returns our module's keys (relative to that module).
:mod:`.adapters` puts them in one call form and :mod:`.checkpoint` composes them, by reference, into
the whole-model converter (``tools/convert_official_checkpoint.py``).
"""

from .common import ReleasedKeyError, rename_keys, split_in_proj

__all__ = ['ReleasedKeyError', 'rename_keys', 'split_in_proj']
