"""The latent Gaussian encoder (section III-C of the paper; stages 5-13 of the architecture)."""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from typing import ClassVar

import torch
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor, nn

from ...ops.serialize import serialize
from ...structures import GridSpec
from ..utils import inject_shared
from ..utils.sample_meta import stack_field
from .encoder_output import EncoderOutput, Gaussians

#: Keys every stream config must give.
STREAM_KEYS = ('level', 'in_channels', 'num_points', 'scale_range')
#: Keys a stream config may give besides those (overrides of its sampler, head and query projection).
OPTIONAL_STREAM_KEYS = ('sampler', 'head', 'query_proj')
#: What the decoder's keypoint features / positions are (``keypoint_feats`` / ``keypoint_coords``).
KEYPOINT_FEATS = ('features', 'query')
KEYPOINT_COORDS = ('sampled', 'means')
#: Per-Gaussian outputs of every stream's GaussianDecodingHead, concatenated over the streams.
GAUSSIAN_KEYS = ('means', 'scales', 'rotations', 'opacities', 'features', 'semantic_logits')
#: The release's query serialisation before the transformer.
RELEASED_SERIALIZATION = dict(depth=8, order='hilbert')


@MODELS.register_module()
class LatentGaussianEncoder(BaseModule):
    """Voxel pyramid -> latent Gaussian streams -> transformer -> Gaussians -> splat -> merge -> V.

    Per stream s (``streams[name]``): :class:`VoxelToGaussianSampler` draws ``num_points``
    voxels of pyramid level ``level``, :class:`GaussianQueryProjection` lifts their features to C, and
    the queries are ordered along a space-filling curve (``serialize_queries``). The released
    :class:`LaGSHierarchicalGaussianTransformer` (``transformer``) refines them in ``num_layers``
    layers: with two streams the coarse stream (``coarse_stream``) runs the coarse ops, the other the
    fine ops, and :class:`SMSALayer` attends across both; with one stream it runs the fine ops only.
    Every stream has its own :class:`GaussianDecodingHead` (``scale_range``); the Gaussians of all
    streams are concatenated and splatted once (:class:`GaussianSplatter`) with features
    ``[e_i, softmax(semantic_logits_i)]``, and the merge (released: :class:`LaGSVoxelAggregateFuse`)
    fuses the splatted features with the pyramid into V.

    Ablations are config edits of one key: ``streams.fine.num_points=4096``; a single stream is
    ``streams=dict(_delete_=True, fine=dict(...))`` with ``coarse_stream=None`` (and
    ``decoder.with_gaussian_attn=False``, checked when the detector is built); ``num_layers`` 1/2/4
    (see ``configs/ablations/``).

    Args:
        streams (Mapping[str, dict]): stream name -> config, in stream order (paper: ``fine``, 8192
            points from V0, then ``coarse``, 512 points from V2). Per stream: ``level`` (pyramid
            index), ``in_channels``, ``num_points``, ``scale_range`` (s_min, s_max) m, optional
            ``sampler`` (overrides of :class:`VoxelToGaussianSampler`, e.g. ``test_mode='topk'``),
            ``head`` (overrides of :class:`GaussianDecodingHead`) and ``query_proj`` (overrides of
            :class:`GaussianQueryProjection`).
        grid (GridSpec | dict): the voxel grid (the detector fills it in from ``model.grid``).
        num_layers (int): encoder depth (paper: 4).
        embed_dims (int): C (paper: 256).
        num_classes (int): semantic classes including free (nuScenes: 18).
        free_class (int | None): label of free space (nuScenes: 17); Gaussians only predict the
            others, free is 1 - occupancy. None: Gaussians predict all classes.
        img_levels (Sequence[int]): indices of the FPN levels passed to the transformer (V99: (0,),
            R50: (0, 1, 2, 3)); their count must be the transformer's ``img_channels``.
        transformer (dict | None): overrides of :class:`LaGSHierarchicalGaussianTransformer` (the
            released ``voxel_transformer``; heads, widths, image channels). ``embed_dims``,
            ``num_layers``, ``point_range`` (the grid range) and ``stream_names`` (``(coarse_stream,
            other)`` with two streams, ``(name,)`` with one) are this encoder's.
        splatter (dict | None): :class:`GaussianSplatter` overrides (e.g. ``cutoff``).
        merge (dict | None): merge config (default type :class:`LaGSVoxelAggregateFuse`, the
            release's; ``main_channels`` is ``embed_dims``).
        loss_semantic (dict | None): :class:`GaussianSemanticLoss` config; None: no auxiliary loss.
        coarse_stream (str | None): the stream that runs the transformer's coarse ops (two streams)
            and whose Gaussians the decoder cross-attends to; default: the last stream when there
            are several, none with one stream.
        decode_layer (int): index of the layer whose queries give the Gaussians' geometry and logits;
            the features e_i always come from the last layer. Default -2, the release's penultimate
            layer; -1 is the paper text's reading (everything from the last layer) and the only choice
            of the one-layer ablation.
        splat_semantics (bool): splat ``[e_i, softmax(logits_i)]`` (default, paper configs: the
            Gaussian semantic loss reads the splatted probabilities) or only e_i (the released
            voxel transformer's output, which its parity fixture compares); without it
            ``semantic_probs`` is None and ``loss_semantic`` is not allowed.
        keypoint_feats (str): the coarse stream's features for the decoder: ``'features'`` (the
            decoded e_i, released, default) or ``'query'`` (the refined queries, the paper text).
        keypoint_coords (str): the coarse stream's positions for the decoder (``coarse_means``):
            ``'sampled'`` (the sampled voxel centres the queries started from, released, default) or
            ``'means'`` (the decoded centres, the paper text); metres either way.
        serialize_queries (dict | None): the space-filling curve every stream's sampled queries are
            ordered along before the transformer (its fine self-attention is a band over that
            order): ``depth`` and ``order`` of :func:`lags.ops.serialize.serialize` (the cell of a
            point is ``floor(coords01 * 2**depth)``); None: the release's ``dict(depth=8,
            order='hilbert')``; a partial dict overrides those keys.
        loss_voxel (dict | None): dense voxel loss on the merge's ``predict_semantics`` logits
            (``forward(logits (B, K, X, Y, Z), labels (B, X, Y, Z), mask (B, X, Y, Z)) -> scalar``);
            needs a merge with ``predict_semantics``. None (default): none.

    Official module paths (released checkpoints) of each family, relative to this encoder:
    ``gaussian_pyramid_projs.{s}`` -> ``query_projs.{i}`` (stream i = s), ``voxel_transformer`` ->
    ``transformer``, ``{cls,reg,emb}_decoder_gauss.{s}`` -> ``heads.{i}``, ``voxel_aggregate`` /
    ``voxel_fuse`` / ``voxel_predictor`` -> ``merge``.
    """

    #: The dataclass :meth:`forward` returns.
    output_type: ClassVar[type[EncoderOutput]] = EncoderOutput

    def __init__(
        self,
        streams: Mapping[str, dict],
        grid: GridSpec | Mapping,
        num_layers: int = 4,
        embed_dims: int = 256,
        num_classes: int = 18,
        free_class: int | None = 17,
        img_levels: Sequence[int] = (0,),
        transformer: dict | None = None,
        splatter: dict | None = None,
        merge: dict | None = None,
        loss_semantic: dict | None = None,
        coarse_stream: str | None = None,
        decode_layer: int = -2,
        splat_semantics: bool = True,
        keypoint_feats: str = 'features',
        keypoint_coords: str = 'sampled',
        serialize_queries: dict | None = None,
        loss_voxel: dict | None = None,
        init_cfg: dict | None = None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        if not isinstance(streams, Mapping) or not streams:
            raise ValueError(
                'streams must be a non-empty dict of stream name -> config '
                '(e.g. dict(fine=..., coarse=...)), '
                f'got {streams!r}'
            )
        streams = {str(name): copy.deepcopy(dict(st)) for name, st in streams.items()}
        if len(streams) > 2:
            raise ValueError(f'the transformer takes one or two streams, got {sorted(streams)}')
        if num_layers < 1:
            raise ValueError(f'num_layers must be >= 1, got {num_layers}')
        if free_class is not None and not 0 <= free_class < num_classes:
            raise ValueError(f'free_class={free_class} is not a class in [0, {num_classes})')
        if not -num_layers <= decode_layer < num_layers:
            raise ValueError(
                f'decode_layer={decode_layer} is not a layer index of {num_layers} layers '
                '(one layer: decode_layer=-1)'
            )
        if keypoint_feats not in KEYPOINT_FEATS or keypoint_coords not in KEYPOINT_COORDS:
            raise ValueError(
                f'keypoint_feats must be one of {KEYPOINT_FEATS} and keypoint_coords one of '
                f'{KEYPOINT_COORDS}, got {keypoint_feats!r}, {keypoint_coords!r}'
            )
        if loss_semantic is not None and not splat_semantics:
            raise ValueError('loss_semantic needs the splatted semantics (splat_semantics=True)')
        for name, st in streams.items():
            missing = set(STREAM_KEYS) - set(st)
            unknown = set(st) - set(STREAM_KEYS) - set(OPTIONAL_STREAM_KEYS)
            if missing or unknown:
                raise ValueError(
                    f'streams.{name}: missing {sorted(missing)}, unknown {sorted(unknown)} '
                    f'(got keys {sorted(st)})'
                )
        serialize_queries = dict(RELEASED_SERIALIZATION, **(serialize_queries or {}))
        if set(serialize_queries) != set(RELEASED_SERIALIZATION):
            raise ValueError(
                f'serialize_queries takes the keys {sorted(RELEASED_SERIALIZATION)}, '
                f'got {sorted(serialize_queries)}'
            )
        self.serialize_queries = serialize_queries
        self.grid = GridSpec.coerce(grid)
        self.stream_names = tuple(streams)
        stream_cfgs = list(streams.values())
        num_streams = len(stream_cfgs)
        self.stream_levels = tuple(int(st['level']) for st in stream_cfgs)
        self.img_levels = tuple(img_levels)
        self.num_classes = num_classes
        self.free_class = free_class
        self.embed_dims = embed_dims
        self.decode_layer = decode_layer
        self.splat_semantics = splat_semantics
        self.keypoint_feats = keypoint_feats
        self.keypoint_coords = keypoint_coords
        if coarse_stream is None and num_streams > 1:
            coarse_stream = self.stream_names[-1]
        if coarse_stream is not None and coarse_stream not in self.stream_names:
            raise ValueError(f'coarse_stream={coarse_stream!r} is not one of the streams {self.stream_names}')
        self.coarse_stream = coarse_stream
        grid = self.grid
        num_sem = num_classes - (free_class is not None)

        self.samplers = nn.ModuleList(
            MODELS.build(
                inject_shared(
                    st.get('sampler'), 'VoxelToGaussianSampler', num_points=st['num_points'], grid=grid
                )
            )
            for st in stream_cfgs
        )
        self.query_projs = nn.ModuleList(
            MODELS.build(
                inject_shared(
                    st.get('query_proj'),
                    'GaussianQueryProjection',
                    in_channels=st['in_channels'],
                    embed_dims=embed_dims,
                )
            )
            for st in stream_cfgs
        )
        # The transformer's stream order is (coarse, fine); one stream is the fine stream alone.
        if num_streams == 2:
            fine_name = next(n for n in self.stream_names if n != coarse_stream)
            transformer_streams = (coarse_stream, fine_name)
        else:
            transformer_streams = self.stream_names
        self.transformer = MODELS.build(
            inject_shared(
                transformer,
                'LaGSHierarchicalGaussianTransformer',
                embed_dims=embed_dims,
                num_layers=num_layers,
                point_range=tuple(self.grid.range),
                stream_names=transformer_streams,
            )
        )
        num_img = len(getattr(self.transformer, 'img_projs', self.img_levels))
        if num_img != len(self.img_levels):
            raise ValueError(
                f'the transformer takes {num_img} image levels, img_levels gives {len(self.img_levels)}'
            )
        self.heads = nn.ModuleList(
            MODELS.build(
                inject_shared(
                    st.get('head'),
                    'GaussianDecodingHead',
                    embed_dims=embed_dims,
                    feat_channels=embed_dims,
                    num_sem_classes=num_sem,
                    scale_range=st['scale_range'],
                    grid=grid,
                )
            )
            for st in stream_cfgs
        )
        self.splatter = MODELS.build(inject_shared(splatter, 'GaussianSplatter', grid=grid))
        self.merge = MODELS.build(inject_shared(merge, 'LaGSVoxelAggregateFuse', main_channels=embed_dims))
        self.loss_semantic = None
        if loss_semantic is not None:
            self.loss_semantic = MODELS.build(
                inject_shared(
                    loss_semantic, 'GaussianSemanticLoss', num_classes=num_classes, free_class=free_class
                )
            )
        self.loss_voxel = None
        if loss_voxel is not None:
            if not callable(getattr(self.merge, 'predict_semantics', None)):
                raise ValueError(
                    f'loss_voxel needs a merge with predict_semantics, got {type(self.merge).__name__}'
                )
            self.loss_voxel = MODELS.build(dict(loss_voxel))

    @property
    def provides_coarse_gaussians(self) -> bool:
        """Whether the output carries ``coarse_feats`` / ``coarse_means`` for the decoder."""
        return self.coarse_stream is not None

    def forward(
        self,
        pyramid: Sequence[Tensor],
        img_feats: Sequence[Tensor],
        lidar2img: Tensor,
        img_shape: Sequence[int],
        generator: torch.Generator | None = None,
        img_padding: Sequence[int] = (0, 0, 0, 0),
    ) -> EncoderOutput:
        """Encode.

        Args:
            pyramid (Sequence[Tensor]): V_0..V_L, each (B, C_l, X_l, Y_l, Z_l)
                (paper: (B, 32, 200, 200, 16), (B, 64, 100, 100, 8), (B, 96, 50, 50, 4)).
            img_feats (Sequence[Tensor]): FPN levels, each (B, N, C, H_l, W_l).
            lidar2img (Tensor): (B, N, 4, 4) grid-frame points -> augmented-image pixels
                (u d, v d, d, 1) (the data's ``grid2img``).
            img_shape (Sequence[int]): (H_img, W_img) pixels.
            generator (torch.Generator | None): randomness of the voxel sampling.
            img_padding (Sequence[int]): (left, right, top, bottom) padding pixels of the images
                (for the transformer's image position encoding).

        Returns:
            EncoderOutput: V, occupancy (eq. (1)), splatted semantic probabilities, the concatenated
            Gaussians, the refined per-stream queries and, with a coarse stream, its features and
            Gaussian centres for the decoder.
        """
        self._check_levels(pyramid, img_feats)
        queries, coords = [], []
        for s, level in enumerate(self.stream_levels):
            query, coord = self._fresh_queries(s, pyramid[level], generator)
            queries.append(query)
            coords.append(coord)
        out, _ = self._encode(
            queries, coords, pyramid, img_feats, lidar2img, img_shape, img_padding, self.stream_names
        )
        return out

    # The steps of :meth:`forward`, shared with the streaming subclass (SGEEncoder), which feeds
    # a memory stream of carried and fresh queries and decodes only some streams.
    def _check_levels(self, pyramid: Sequence[Tensor], img_feats: Sequence[Tensor]) -> None:
        """Raises when the pyramid or the FPN has fewer levels than the streams / ``img_levels`` read."""
        if len(pyramid) <= max(self.stream_levels):
            raise ValueError(
                f'pyramid has {len(pyramid)} levels, streams need level {max(self.stream_levels)}'
            )
        if len(img_feats) <= max(self.img_levels):
            raise ValueError(f'img_feats has {len(img_feats)} levels, img_levels asks for {self.img_levels}')

    def _fresh_queries(
        self, stream: int, volume: Tensor, generator: torch.Generator | None
    ) -> tuple[Tensor, Tensor]:
        """Samples stream ``stream``'s voxels of ``volume`` (B, C_l, X_l, Y_l, Z_l), projects them to
        (B, P, C) queries and orders them along the curve; returns the queries and (B, P, 3) metres."""
        sample = self.samplers[stream](volume, generator=generator)
        query = self.query_projs[stream](sample['feats'])
        query, coord, _ = self._serialize(query, sample['coords'].to(query.dtype))
        return query, coord

    def _curve_order(self, coords: Tensor) -> Tensor:
        """(B, P) permutation sorting (B, P, 3) metric coordinates along the curve of
        ``serialize_queries`` (cells ``floor(coords01 * 2**depth)``; ties keep the input order)."""
        depth, order = int(self.serialize_queries['depth']), self.serialize_queries['order']
        cells = (self.grid.normalise(coords) * (1 << depth)).long().clamp(0, (1 << depth) - 1)
        codes = serialize(cells.reshape(-1, 3), depth, order).view(cells.shape[:-1])
        return torch.argsort(codes, dim=1, stable=True)

    def _serialize(self, query: Tensor, coords: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Sorts one stream's (B, P, C) queries and (B, P, 3) metric coordinates along the curve;
        returns both sorted and the (B, P) permutation (sorted index -> input index)."""
        perm = self._curve_order(coords)
        query = query.gather(1, perm[..., None].expand(-1, -1, query.shape[-1]))
        return query, coords.gather(1, perm[..., None].expand(-1, -1, 3)), perm

    def _run_transformer(
        self, queries: list[Tensor], coords: list[Tensor], imgs, lidar2img: Tensor, img_shape, img_padding
    ) -> list[list[Tensor]]:
        """The ``transformer`` on [0, 1]-normalised coordinates; per stream the list of every layer's
        (B, P, C) output."""
        names = self.stream_names
        out = self.transformer(
            img_feats=imgs,
            queries=dict(zip(names, queries)),
            coords01={n: self.grid.normalise(c) for n, c in zip(names, coords)},
            ego2img=lidar2img,
            img2ego=torch.linalg.inv(lidar2img.double()).to(lidar2img.dtype),
            img_hw=tuple(int(v) for v in img_shape[:2]),
            img_padding=img_padding,
        )
        return [list(out[n].unbind(1)) for n in names]

    def _encode(
        self,
        queries: list[Tensor],
        coords: list[Tensor],
        pyramid: Sequence[Tensor],
        img_feats: Sequence[Tensor],
        lidar2img: Tensor,
        img_shape: Sequence[int],
        img_padding: Sequence[int],
        decode: Sequence[str],
    ) -> tuple[EncoderOutput, dict[str, dict[str, Tensor]]]:
        """Transformer -> Gaussian heads of the ``decode`` streams (``heads[i]`` decodes ``decode[i]``)
        -> splat -> merge, from every stream's serialized (B, P, C) queries and (B, P, 3) centres.

        Returns:
            tuple: the ``output_type`` (an :class:`EncoderOutput`; a subclass's further fields keep
            their defaults) with the last layer's ``queries``, and per decoded stream its head's
            outputs.
        """
        imgs = [img_feats[i] for i in self.img_levels]
        per_layer = self._run_transformer(queries, coords, imgs, lidar2img, img_shape, img_padding)
        queries = [q[-1] for q in per_layer]
        decoded = {}
        for head, name in zip(self.heads, decode):
            s = self.stream_names.index(name)
            q = per_layer[s]
            decoded[name] = head(
                q[self.decode_layer],
                coords[s],
                feature_query=None if self.decode_layer in (-1, len(q) - 1) else q[-1],
            )
        gaussians = Gaussians(
            **{key: torch.cat([decoded[n][key] for n in decode], 1) for key in GAUSSIAN_KEYS},
            stream_sizes=[queries[self.stream_names.index(n)].shape[1] for n in decode],
            stream_names=list(decode),
        )
        occ, semantic_probs, voxel_feats, voxel_logits = self._splat_and_merge(gaussians, pyramid)
        coarse_feats = coarse_means = None
        if self.coarse_stream is not None:
            # An undecoded coarse stream (SGE) is only allowed with keypoint_feats='query' and
            # keypoint_coords='sampled', which read no head output.
            c = self.stream_names.index(self.coarse_stream)
            head_out = decoded.get(self.coarse_stream)
            coarse_feats = head_out['features'] if self.keypoint_feats == 'features' else queries[c]
            coarse_means = coords[c] if self.keypoint_coords == 'sampled' else head_out['means']
        out = self.output_type(
            voxel_feats=voxel_feats,
            occupancy=occ,
            semantic_probs=semantic_probs,
            gaussians=gaussians,
            queries=queries,
            coords=coords,
            coarse_feats=coarse_feats,
            coarse_means=coarse_means,
            voxel_logits=voxel_logits,
        )
        return out, decoded

    def _splat_and_merge(
        self, gaussians: Gaussians, pyramid: Sequence[Tensor]
    ) -> tuple[Tensor, Tensor | None, Tensor, Tensor | None]:
        """Splats the Gaussians (with their class probabilities when ``splat_semantics``) and merges
        with the pyramid; returns occupancy (B, X, Y, Z), semantic probabilities (B, K', X, Y, Z) or
        None, V (B, C, X, Y, Z) and the merge's voxel logits or None."""
        splat_in = gaussians.features
        if self.splat_semantics:
            probs = gaussians.semantic_logits.softmax(-1)
            splat_in = torch.cat([gaussians.features, probs.to(gaussians.features.dtype)], -1)
        occ, feat = self.splatter(
            gaussians.means, gaussians.scales, gaussians.rotations, gaussians.opacities, splat_in
        )
        semantic_probs = None
        splat_feats = feat
        if self.splat_semantics:
            splat_feats, semantic_probs = feat.split(
                [self.embed_dims, feat.shape[1] - self.embed_dims], dim=1
            )
        voxel_feats = self.merge(splat_feats.to(pyramid[0].dtype), pyramid)
        predict = getattr(self.merge, 'predict_semantics', None)
        voxel_logits = predict(voxel_feats) if callable(predict) else None
        return occ, semantic_probs, voxel_feats, voxel_logits

    def loss(self, encoder_out: EncoderOutput, batch_data_samples: Sequence) -> dict[str, Tensor]:
        """Auxiliary Gaussian semantic loss and dense voxel loss (empty dict when neither is set).

        Args:
            encoder_out (EncoderOutput): output of :meth:`forward`.
            batch_data_samples (Sequence[Det3DDataSample]): B samples with ``gt_pano_sem`` (X, Y, Z)
                Occ3D labels and ``mask_camera`` (X, Y, Z) visible mask (``LaGSLoadOccPanopticGT``).

        Returns:
            dict[str, Tensor]: ``loss_gaussian_sem`` and, with ``loss_voxel``, ``loss_voxel``
            (scalars, weighted).
        """
        if self.loss_semantic is None and self.loss_voxel is None:
            return {}
        dev = encoder_out.voxel_feats.device
        voxel_semantics = stack_field(batch_data_samples, 'gt_pano_sem', dev, 'LaGSLoadOccPanopticGT').long()
        mask_camera = stack_field(batch_data_samples, 'mask_camera', dev, 'LaGSLoadOccPanopticGT').bool()
        losses = {}
        if self.loss_semantic is not None:
            losses['loss_gaussian_sem'] = self.loss_semantic(
                encoder_out.semantic_probs, encoder_out.occupancy, voxel_semantics, mask_camera
            )
        if self.loss_voxel is not None:
            if encoder_out.voxel_logits is None:
                raise ValueError('loss_voxel: the encoder output has no voxel_logits')
            losses['loss_voxel'] = self.loss_voxel(encoder_out.voxel_logits, voxel_semantics, mask_camera)
        return losses


@MODELS.register_module()
class GaussianEncoder(LatentGaussianEncoder):
    """The design's stage name for :class:`LatentGaussianEncoder` (identical behaviour)."""
