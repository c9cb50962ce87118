"""Key mapping of the released ``tracking_head.`` block (plus the model-level instance-query entries
``reference_points``, ``query_embedding`` and, stage 2 only, ``query_feat_embedding``) onto
:class:`lags.models.decoders.LaGSDualStreamTrackingHead`."""

from __future__ import annotations

import re
from collections.abc import Mapping

from torch import Tensor

from .common import rename_keys

#: Released op index within a stream (``operations.K``, K mod 6) -> our block of the decoder layer.
_STREAM_OPS = ('self_attn', 'img_attn', 'voxel_attn', 'gauss_attn', 'stream_attn', 'ffn')
_OPS_PER_STREAM = len(_STREAM_OPS)


def _decoder_op(match: re.Match, value: Tensor) -> dict[str, Tensor]:
    layer, op, rest = match.group(1), int(match.group(2)), match.group(3)
    stream = 'sem_layers' if op < _OPS_PER_STREAM else 'inst_layers'
    block = _STREAM_OPS[op % _OPS_PER_STREAM]
    prefix = f'{stream}.{layer}.'
    if block == 'voxel_attn':
        if rest.startswith('norm.'):
            return {prefix + 'voxel_' + rest: value}
        name = rest[len('attn.') :]
        if name == 'value_proj.weight':  # 1x1x1 Conv3d kernel -> Linear weight (no axis to reorder)
            value = value.reshape(value.shape[0], value.shape[1])
        return {f'{prefix}voxel_attn.{name}': value}
    if block == 'ffn':
        return {prefix + ('ffn_norm.' + rest[len('norm.') :] if rest.startswith('norm.') else rest): value}
    return {f'{prefix}{block}.{rest}': value}


_HEAD_RULES = [
    (r'semantic_queries\.weight', 'sem_content.weight'),
    (r'semantic_query_embeddings\.weight', 'sem_pos.weight'),
    (r'semantic_reference_points\.weight', 'sem_ref.weight'),
    (r'posenc_perspective\.adapter\.([02])\.(weight|bias)', r'img_perspective_embedding.encoder.\1.\2'),
    (r'posenc_image\.adapter\.([02])\.(weight|bias)', r'img_sine_embedding.encoder.\1.\2'),
    (r'posenc_keypoint\.adapter\.0\.(weight|bias)', r'keypoint_pos_mlp.layers.0.\1'),
    (r'posenc_keypoint\.adapter\.2\.(weight|bias)', r'keypoint_pos_mlp.layers.1.\1'),
    (r'input_proj\.(weight|bias)', r'input_proj.\1'),
    (
        r'transformer\.decoder\.layers\.(\d+)\.operations\.(\d+)\.op\.((?:attn|norm|ffn)\..+)',
        _decoder_op,
    ),
    (r'mask_decoder_instance\.(\d+)\.(weight|bias)', r'inst_mask_head.\1.\2'),
    (r'mask_decoder_semantic\.(\d+)\.(weight|bias)', r'sem_mask_head.\1.\2'),
    (r'cls_decoder_instance\.(\d+)\.(weight|bias)', r'inst_cls_head.\1.\2'),
    (r'cls_decoder_semantic\.(\d+)\.(weight|bias)', r'sem_cls_head.\1.\2'),
    (r'reg_decoder_instance\.(\d+)\.(weight|bias)', r'box_head.\1.\2'),
]

_TOP_RULES = [
    (r'reference_points\.weight', 'inst_ref.weight'),
    (r'query_embedding\.0\.(weight|bias)', r'inst_pos_mlp.layers.0.\1'),
    (r'query_embedding\.2\.(weight|bias)', r'inst_pos_mlp.layers.1.\1'),
    (r'query_feat_embedding\.weight', 'inst_content.weight'),
]

#: Model-level official prefixes the head takes (besides ``tracking_head.``).
TOP_LEVEL_PREFIXES = ('reference_points.', 'query_embedding.', 'query_feat_embedding.')


def convert_tracking_head(
    head_state: Mapping[str, Tensor], top_state: Mapping[str, Tensor]
) -> dict[str, Tensor]:
    """Maps the released head onto ``LaGSDualStreamTrackingHead``.

    Args:
        head_state: the checkpoint's ``tracking_head.*`` entries with that prefix removed.
        top_state: the model-level ``reference_points.*``, ``query_embedding.*`` and (stage 2)
            ``query_feat_embedding.*`` entries, keys as in the checkpoint (no prefix to remove).

    Returns:
        Our state dict (keys relative to the head module). Build the head with
        ``learned_query_feats=('query_feat_embedding.weight' in top_state)``.

    Raises:
        ReleasedKeyError: an official key without a mapping.
    """
    out = rename_keys(head_state, _HEAD_RULES, block='tracking_head')
    top = rename_keys(top_state, _TOP_RULES, block='tracking_head (model-level queries)')
    clash = sorted(set(out) & set(top))
    if clash:
        raise ValueError(f'tracking_head: model-level entries clash with head entries {clash}')
    out.update(top)
    return out
