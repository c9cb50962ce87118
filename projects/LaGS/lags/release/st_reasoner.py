"""Key mapping of the released ST-Refiner (official ``st_reasoner.``, stage-2 checkpoints only) onto
the learned parts of :class:`lags.models.tracking_heads.PFTrackRefiner` (its ``reasoner``).

Official layout: three ``TemporalTransformer``\\ s (``hist_temporal_transformer``,
``spatial_transformer``, ``fut_temporal_transformer``), each ``decoder.layers.L.operations.K.op`` with
K = 0 self-attention, 1 cross-attention (packed ``attn.in_proj_*``, ``attn.out_proj``, post-norm
``norm``), 2 FFN (``ffn.0``, ``ffn.3``, ``norm``); the MLPs ``track_cls`` / ``track_reg`` /
``future_reg`` (Linear 0, 3, 6; LayerNorm 1, 4) and ``ts_query_embed`` (Linear 0, 2). Ours keeps the
MLP indices and mmdet's ``DetrTransformerDecoderLayer`` names (``self_attn.attn`` / ``cross_attn.attn``
keep the packed q/k/v, ``ffn.layers.0.0`` / ``ffn.layers.1``, ``norms.0..2``). Nothing is reshaped.
"""

from __future__ import annotations

from collections.abc import Mapping

from torch import Tensor

from .common import rename_keys

_STACKS = {
    'hist_temporal_transformer': 'history_temporal',
    'spatial_transformer': 'history_spatial',
    'fut_temporal_transformer': 'future_temporal',
}
_BRANCHES = {'track_cls': 'cls_branch', 'track_reg': 'box_branch', 'future_reg': 'motion_branch'}


def _rules(prefix: str) -> list[tuple[str, str]]:
    rules: list[tuple[str, str]] = []
    for released, ours in _STACKS.items():
        layer = rf'{released}\.decoder\.layers\.(\d+)\.operations\.'
        head = rf'{prefix}{ours}.\1.'
        rules += [
            (
                layer + r'0\.op\.attn\.(in_proj_weight|in_proj_bias|out_proj\.weight|out_proj\.bias)',
                head + r'self_attn.attn.\2',
            ),
            (layer + r'0\.op\.norm\.(weight|bias)', head + r'norms.0.\2'),
            (
                layer + r'1\.op\.attn\.(in_proj_weight|in_proj_bias|out_proj\.weight|out_proj\.bias)',
                head + r'cross_attn.attn.\2',
            ),
            (layer + r'1\.op\.norm\.(weight|bias)', head + r'norms.1.\2'),
            (layer + r'2\.op\.ffn\.0\.(weight|bias)', head + r'ffn.layers.0.0.\2'),
            (layer + r'2\.op\.ffn\.3\.(weight|bias)', head + r'ffn.layers.1.\2'),
            (layer + r'2\.op\.norm\.(weight|bias)', head + r'norms.2.\2'),
        ]
    for released, ours in _BRANCHES.items():
        rules.append((rf'{released}\.([01346])\.(weight|bias)', rf'{prefix}{ours}.\1.\2'))
    rules.append((r'ts_query_embed\.([02])\.(weight|bias)', rf'{prefix}time_mlp.\1.\2'))
    return rules


def convert_st_reasoner(state: Mapping[str, Tensor], *, prefix: str = 'reasoner.') -> dict[str, Tensor]:
    """Official ``st_reasoner.*`` keys (block prefix removed) -> our keys.

    Args:
        state: the block's official state dict.
        prefix: prepended to our keys; the default ``'reasoner.'`` gives keys relative to
            ``PFTrackRefiner`` (detector path ``refiner.``), ``''`` relative to its ``reasoner``.

    Raises:
        ReleasedKeyError: an official key that has no counterpart.
    """
    return rename_keys(state, _rules(prefix), block='st_reasoner')
