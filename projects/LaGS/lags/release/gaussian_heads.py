"""Official keys of the released model's Gaussian decoders and query projections -> ours.

Official blocks, one entry per stream (``coarse``, ``fine``):

* ``cls_decoder_gauss.<stream>.``, ``reg_decoder_gauss.<stream>.`` and ``emb_decoder_gauss.<stream>.``:
  the class / regression / embedding MLPs of one stream, which together become one
  :class:`~lags.models.encoders.GaussianDecodingHead` (its three MLPs) as ``semantic_decoder``,
  ``geometry_decoder`` and ``feature_decoder``. The layer indices are the same (Linear at 0, 3, 6;
  LayerNorm at 1, 4 for cls/emb). Nothing is axis-ordered here: the regression output's centre offset
  and quaternion are in (x, y, z) and (w, x, y, z) order in both implementations.
* ``gaussian_pyramid_projs.<stream>.``: Linear, ReLU, Linear ->
  :class:`~lags.models.encoders.GaussianQueryProjection` ``layers.0`` / ``layers.2``.
"""

from __future__ import annotations

from collections.abc import Mapping

from torch import Tensor

from .common import ReleasedKeyError, rename_keys

#: Official decoder name -> our attribute of GaussianDecodingHead.
HEAD_DECODERS = {'cls': 'semantic_decoder', 'reg': 'geometry_decoder', 'emb': 'feature_decoder'}
_PARAM = r'(\d+)\.(weight|bias)'


def convert_gaussian_head(
    cls_state: Mapping[str, Tensor], reg_state: Mapping[str, Tensor], emb_state: Mapping[str, Tensor]
) -> dict[str, Tensor]:
    """One stream's three official decoders -> the state dict of a ``GaussianDecodingHead``.

    Args:
        cls_state: keys of ``cls_decoder_gauss.<stream>.`` without that prefix (``0.weight`` ...).
        reg_state: keys of ``reg_decoder_gauss.<stream>.`` without the prefix.
        emb_state: keys of ``emb_decoder_gauss.<stream>.`` without the prefix.

    Returns:
        dict[str, Tensor]: ``semantic_decoder.*``, ``geometry_decoder.*``, ``feature_decoder.*``.

    Raises:
        ReleasedKeyError: an official key outside the decoder layout.
    """
    out: dict[str, Tensor] = {}
    for kind, state in zip(HEAD_DECODERS, (cls_state, reg_state, emb_state)):
        ours = HEAD_DECODERS[kind]
        mapped = rename_keys(state, [(_PARAM, rf'{ours}.\1.\2')], block=f'{kind}_decoder_gauss')
        if not mapped:
            raise ReleasedKeyError(f'{kind}_decoder_gauss: the official state is empty')
        out.update(mapped)
    return out


def convert_query_projection(state: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """``gaussian_pyramid_projs.<stream>.`` keys (prefix removed) -> a ``GaussianQueryProjection``'s.

    Raises:
        ReleasedKeyError: a key other than ``{0,2}.{weight,bias}``.
    """
    return rename_keys(state, [(r'([02])\.(weight|bias)', r'layers.\1.\2')], block='gaussian_pyramid_projs')
