"""One layer of the released Gaussian transformer: a coarse and a fine stream, or the fine stream alone."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor

from .multi_stream_serialized_attention import SMSALayer
from .multiview_deformable_cross_attention import LaGSMultiViewDeformableCrossAttention
from .post_norm_attention import LaGSPostNormAttention
from .post_norm_ffn import LaGSPostNormFFN
from .sliding_window_self_attention import LaGSSlidingWindowSelfAttention

#: The ops of a two-stream layer in execution order (the released ``operations.K`` indices 0..8).
LAYER_OPS = (
    'coarse_self_attn',
    'coarse_img_attn',
    'coarse_ffn',
    'fine_self_attn',
    'fine_img_attn',
    'fine_ffn',
    'cross_stream_attn',
    'coarse_post_ffn',
    'fine_post_ffn',
)
#: The ops of a one-stream (fine only) layer: :data:`LAYER_OPS` without the coarse and cross-stream ones.
FINE_ONLY_OPS = ('fine_self_attn', 'fine_img_attn', 'fine_ffn', 'fine_post_ffn')


@MODELS.register_module()
class LaGSHierarchicalGaussianLayer(BaseModule):
    """Coarse stream: global self-attention, attention to all image tokens, FFN; fine stream:
    sliding-window self-attention, deformable spatial cross-attention, FFN; then serialized
    attention over both streams (:class:`SMSALayer`); then one more FFN per stream. Every op is
    post-norm.

    With one stream name the layer is the fine stream alone (the paper's one-stream ablations, LaGS-1s):
    the ops of :data:`FINE_ONLY_OPS`, i.e. the two-stream layer with the coarse ops and the
    cross-stream attention removed; its op names (and so its state-dict keys) are the two-stream
    layer's fine ones.

    Args:
        embed_dims (int): C.
        num_heads (int): heads of every attention op.
        ffn_hidden (int): FFN width (released: 512).
        fine_window (int): band of the fine self-attention (released: 1024).
        num_img_levels (int): image levels of the spatial cross-attention (V99 1, R50 4).
        num_points (int): sampling points of the spatial cross-attention (released: 8).
        stream_names (Sequence[str]): ``(coarse, fine)`` names, also the SMSA's stream order, or
            ``(fine,)`` for the fine stream alone.
        smsa (dict | None): :class:`SMSALayer` overrides (window, coord_range, ...); two streams only.
        dropout (float): residual-branch dropout of every op (off in eval).
    """

    def __init__(
        self,
        embed_dims: int = 256,
        num_heads: int = 8,
        ffn_hidden: int = 512,
        fine_window: int = 1024,
        num_img_levels: int = 1,
        num_points: int = 8,
        stream_names: Sequence[str] = ('coarse', 'fine'),
        smsa: dict | None = None,
        dropout: float = 0.1,
        init_cfg=None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        if len(stream_names) not in (1, 2) or len(set(stream_names)) != len(stream_names):
            raise ValueError(
                'LaGSHierarchicalGaussianLayer: needs (coarse, fine) or (fine,) stream names, '
                f'got {tuple(stream_names)}'
            )
        self.stream_names = tuple(str(s) for s in stream_names)
        self.two_streams = len(self.stream_names) == 2
        self.ops = LAYER_OPS if self.two_streams else FINE_ONLY_OPS
        attn = dict(embed_dims=embed_dims, num_heads=num_heads, dropout=dropout)
        ffn = dict(embed_dims=embed_dims, hidden_dims=ffn_hidden, dropout=dropout)
        # Attributes in the released op order (the state dict's key order).
        if self.two_streams:
            self.coarse_self_attn = LaGSPostNormAttention(**attn)
            self.coarse_img_attn = LaGSPostNormAttention(**attn)
            self.coarse_ffn = LaGSPostNormFFN(**ffn)
        self.fine_self_attn = LaGSSlidingWindowSelfAttention(window=fine_window, **attn)
        self.fine_img_attn = LaGSMultiViewDeformableCrossAttention(
            num_levels=num_img_levels, num_points=num_points, **attn
        )
        self.fine_ffn = LaGSPostNormFFN(**ffn)
        if self.two_streams:
            self.cross_stream_attn = SMSALayer(stream_names=self.stream_names, **{**attn, **(smsa or {})})
            self.coarse_post_ffn = LaGSPostNormFFN(**ffn)
        self.fine_post_ffn = LaGSPostNormFFN(**ffn)

    def forward(
        self, coarse: Tensor | None, fine: Tensor, context: Mapping, trace: dict | None = None
    ) -> tuple[Tensor | None, Tensor]:
        """coarse (B, P_c, C) (None for the fine stream alone), fine (B, P_f, C), ``context`` from
        :meth:`LaGSHierarchicalGaussianTransformer.prepare` -> updated (coarse, fine).

        ``trace``: when a dict, every op's output is stored under its :data:`LAYER_OPS` name
        (the SMSA as ``cross_stream_attn.<stream>``).
        """
        if (coarse is None) == self.two_streams:
            raise ValueError(
                f'LaGSHierarchicalGaussianLayer with streams {self.stream_names}: coarse queries must be '
                f'{"given" if self.two_streams else "None"}'
            )
        f_name = self.stream_names[-1]
        f_pos = context['query_pos'][f_name]

        def record(name: str, value: Tensor) -> Tensor:
            if trace is not None:
                trace[name] = value
            return value

        if self.two_streams:
            c_name = self.stream_names[0]
            c_pos = context['query_pos'][c_name]
            coarse = record('coarse_self_attn', self.coarse_self_attn(coarse, c_pos))
            coarse = record(
                'coarse_img_attn',
                self.coarse_img_attn(
                    coarse,
                    c_pos,
                    context['img_tokens'],
                    context['img_tokens_pos'],
                    context['img_tokens_mask'],
                ),
            )
            coarse = record('coarse_ffn', self.coarse_ffn(coarse))
        fine = record('fine_self_attn', self.fine_self_attn(fine, f_pos))
        fine = record(
            'fine_img_attn',
            self.fine_img_attn(
                fine, f_pos, context['img_feats'], context['ref_points'][f_name], context['ref_valid'][f_name]
            ),
        )
        fine = record('fine_ffn', self.fine_ffn(fine))
        if self.two_streams:
            coarse, fine = self.cross_stream_attn(
                [coarse, fine], [c_pos, f_pos], [context['coords'][c_name], context['coords'][f_name]]
            )
            record(f'cross_stream_attn.{c_name}', coarse)
            record(f'cross_stream_attn.{f_name}', fine)
            coarse = record('coarse_post_ffn', self.coarse_post_ffn(coarse))
        fine = record('fine_post_ffn', self.fine_post_ffn(fine))
        return coarse, fine
