"""Key mapping of the released ``voxel_transformer.`` block (HierarchicalOccupancyTransformer) onto
:class:`lags.models.layers.LaGSHierarchicalGaussianTransformer`.

Official (prefix removed) -> ours:

- ``image_proj.l{i}.*`` -> ``img_projs.{i}.*``
- ``keypoint_pos_embs.{stream}.adapter.{0,2}.*`` -> ``query_pos_embeds.{stream}.mlp.{0,2}.*``
- ``posenc_perspective.adapter.{0,2}.*`` -> ``ray_pos_embed.mlp.{0,2}.*``
- ``posenc_image.adapter.{0,2}.*`` -> ``image_pos_embed.mlp.{0,2}.*``
- ``transformer.layers.{L}.operations.{K}.op.*`` -> ``layers.{L}.<op K>.*`` with the ops of
  :data:`lags.models.layers.LAYER_OPS`; inside them FFN ``ffn.0`` / ``ffn.3`` -> ``fc_in`` /
  ``fc_out``, the deformable attention's ``attn.msda.*`` -> its own names, ``attn.output_proj`` ->
  ``output_proj``, SMSA ``level_embeddings`` -> ``stream_embeds``; ``nn.MultiheadAttention``'s packed
  ``attn.in_proj_*`` is kept as it is (our op uses the same module).

No tensor is reshaped: the block has no voxel-axis-ordered weights (the deformable offsets are
image (x, y)).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from torch import Tensor

from ..models.layers.hierarchical_gaussian_layer import LAYER_OPS
from .common import ReleasedKeyError, rename_keys
from .gaussian_heads import convert_gaussian_head, convert_query_projection
from .voxel_cnn import convert_voxel_merge

#: The released key prefixes the encoder consumes (:func:`convert_encoder`'s ``parts``).
ENCODER_PREFIXES = (
    'gaussian_pyramid_projs.',
    'voxel_transformer.',
    'cls_decoder_gauss.',
    'reg_decoder_gauss.',
    'emb_decoder_gauss.',
    'voxel_aggregate.',
    'voxel_fuse.',
    'voxel_predictor.',
)
_OP = r'transformer\.layers\.(\d+)\.operations\.{k}\.op\.'
_FFN_OPS = {2: 'coarse_ffn', 5: 'fine_ffn', 7: 'coarse_post_ffn', 8: 'fine_post_ffn'}


def _rules(streams: tuple[str, ...]) -> list:
    stream = '|'.join(streams)
    rules = [
        (r'image_proj\.l(\d+)\.(weight|bias)', r'img_projs.\1.\2'),
        (rf'keypoint_pos_embs\.({stream})\.adapter\.([02])\.(weight|bias)', r'query_pos_embeds.\1.mlp.\2.\3'),
        (r'posenc_perspective\.adapter\.([02])\.(weight|bias)', r'ray_pos_embed.mlp.\1.\2'),
        (r'posenc_image\.adapter\.([02])\.(weight|bias)', r'image_pos_embed.mlp.\1.\2'),
    ]
    for k, name in ((0, LAYER_OPS[0]), (1, LAYER_OPS[1])):
        rules.append((_OP.format(k=k) + r'((?:attn|norm)\..+)', rf'layers.\1.{name}.\2'))
    for k, name in _FFN_OPS.items():
        op = _OP.format(k=k)
        rules += [
            (op + r'ffn\.0\.(weight|bias)', rf'layers.\1.{name}.fc_in.\2'),
            (op + r'ffn\.3\.(weight|bias)', rf'layers.\1.{name}.fc_out.\2'),
            (op + r'norm\.(weight|bias)', rf'layers.\1.{name}.norm.\2'),
        ]
    rules += [
        (
            _OP.format(k=3) + r'((?:q_proj|k_proj|v_proj|out_proj|norm)\.(?:weight|bias))',
            r'layers.\1.fine_self_attn.\2',
        ),
        (
            _OP.format(k=4)
            + r'attn\.msda\.((?:sampling_offsets|attention_weights|value_proj)\.(?:weight|bias))',
            r'layers.\1.fine_img_attn.\2',
        ),
        (_OP.format(k=4) + r'attn\.(output_proj\.(?:weight|bias))', r'layers.\1.fine_img_attn.\2'),
        (_OP.format(k=4) + r'(norm\.(?:weight|bias))', r'layers.\1.fine_img_attn.\2'),
        (_OP.format(k=6) + r'level_embeddings\.weight', r'layers.\1.cross_stream_attn.stream_embeds.weight'),
        (
            _OP.format(k=6) + rf'((?:q_proj|k_proj|v_proj|out_proj)\.(?:{stream})\.(?:weight|bias))',
            r'layers.\1.cross_stream_attn.\2',
        ),
        (_OP.format(k=6) + r'(norm\.(?:weight|bias))', r'layers.\1.cross_stream_attn.\2'),
    ]
    return rules


def convert_voxel_transformer(
    state: Mapping[str, Tensor], stream_names: tuple[str, ...] = ('coarse', 'fine')
) -> dict[str, Tensor]:
    """Official ``voxel_transformer.*`` tensors (prefix removed) -> the state dict of
    :class:`LaGSHierarchicalGaussianTransformer` (module-relative keys).

    Args:
        state: the block's official keys without ``voxel_transformer.``.
        stream_names: the official stream names (which are also ours).

    Raises:
        ReleasedKeyError: an official key outside the block's known families.
    """
    return rename_keys(state, _rules(tuple(stream_names)), block='voxel_transformer')


def _per_stream(state: Mapping[str, Tensor], stream: str) -> dict[str, Tensor]:
    head = f'{stream}.'
    return {k[len(head) :]: v for k, v in state.items() if k.startswith(head)}


def convert_encoder(
    parts: Mapping[str, Mapping[str, Tensor]],
    stream_order: Sequence[str] = ('fine', 'coarse'),
    decode_streams: Sequence[str] | None = None,
) -> dict[str, Tensor]:
    """The released encoder's blocks -> the state dict of a :class:`LatentGaussianEncoder` built with
    the released options (``transformer``, per-stream query projections and MLP heads,
    :class:`LaGSVoxelAggregateFuse` merge).

    Released -> ours (encoder-relative): ``gaussian_pyramid_projs.{s}`` -> ``query_projs.{i}``,
    ``{cls,reg,emb}_decoder_gauss.{s}`` -> ``heads.{i}``, ``voxel_transformer`` -> ``transformer``,
    ``voxel_aggregate`` / ``voxel_fuse`` / ``voxel_predictor`` -> ``merge``; ``i`` is the position of
    stream ``s`` in ``stream_order`` (the encoder config's stream order).

    Args:
        parts: released prefix (``'voxel_transformer.'`` ...) -> that block's keys, prefix removed.
        stream_order: the encoder's streams in config order.
        decode_streams: the streams with Gaussian decoders, ``heads.{j}`` = stream ``decode_streams[j]``
            (SGE: ``('fine',)``, its release has no coarse decoders); None: every stream (LaGS,
            ``heads.{i}`` in ``stream_order``).

    Raises:
        ReleasedKeyError: a missing block, a stream without keys or a key no mapping covers (also keys
            of a stream not in ``stream_order``).
    """
    missing = [p for p in ENCODER_PREFIXES if not parts.get(p)]
    if missing:
        raise ReleasedKeyError(f'encoder: no keys under {missing}')
    streams = tuple(stream_order)
    decoded = streams if decode_streams is None else tuple(decode_streams)
    for prefix, allowed in (
        ('gaussian_pyramid_projs.', streams),
        ('cls_decoder_gauss.', decoded),
        ('reg_decoder_gauss.', decoded),
        ('emb_decoder_gauss.', decoded),
    ):
        extra = sorted({k.split('.', 1)[0] for k in parts[prefix]} - set(allowed))
        if extra:
            raise ReleasedKeyError(
                f'{prefix}: streams {extra} are not among the encoder streams {allowed}'
                + ('' if decode_streams is None else ' that the model decodes into Gaussians')
            )
    out: dict[str, Tensor] = {}
    for idx, stream in enumerate(streams):
        proj = _per_stream(parts['gaussian_pyramid_projs.'], stream)
        if not proj:
            raise ReleasedKeyError(f'encoder: stream {stream!r} has no projection keys')
        out.update({f'query_projs.{idx}.{k}': v for k, v in convert_query_projection(proj).items()})
    for idx, stream in enumerate(decoded):
        heads = [_per_stream(parts[f'{kind}_decoder_gauss.'], stream) for kind in ('cls', 'reg', 'emb')]
        if not all(heads):
            raise ReleasedKeyError(f'encoder: stream {stream!r} has no decoder keys')
        out.update({f'heads.{idx}.{k}': v for k, v in convert_gaussian_head(*heads).items()})
    transformer = convert_voxel_transformer(parts['voxel_transformer.'])
    out.update({f'transformer.{k}': v for k, v in transformer.items()})
    merge = convert_voxel_merge(parts['voxel_aggregate.'], parts['voxel_fuse.'], parts['voxel_predictor.'])
    out.update({f'merge.{k}': v for k, v in merge.items()})
    return out
