"""The latent Gaussian encoder (section III-C of the paper; stages 5-13 of the architecture)."""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence

import torch
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor, nn

from ...structures import GridSpec
from ..utils import inject_shared
from .encoder_output import EncoderOutput, Gaussians

#: Keys every stream config must give.
STREAM_KEYS = ('level', 'in_channels', 'num_points', 'scale_range', 'layer')
#: Keys a stream config may give besides those.
OPTIONAL_STREAM_KEYS = ('sampler', 'head')
#: Per-Gaussian outputs of every stream's GaussianDecodingHead, concatenated over the streams.
GAUSSIAN_KEYS = ('means', 'scales', 'rotations', 'opacities', 'features', 'semantic_logits')


@MODELS.register_module()
class LatentGaussianEncoder(BaseModule):
    """Voxel pyramid -> latent Gaussian streams -> transformer -> Gaussians -> splat -> U-Net merge -> V.

    Per stream s (``streams[name]``): :class:`VoxelToGaussianSampler` draws ``num_points``
    voxels of pyramid level ``level``, a linear layer lifts their features to C, and a Fourier
    embedding of their voxel centres is the positional term. Each of ``num_layers`` layers runs every
    stream's own layer (``layer`` config: :class:`LaGSFineStreamLayer` or
    :class:`LaGSCoarseStreamLayer`) and then, with more than one stream, :class:`SMSALayer`. Every
    stream has its own :class:`GaussianDecodingHead` (``scale_range``); the Gaussians of all streams
    are concatenated and splatted once (:class:`GaussianSplatter`) with features
    ``[e_i, softmax(semantic_logits_i)]``, and :class:`VoxelUNetMerge` fuses the splatted features with
    the pyramid into V.

    Ablations are config edits of one key: ``streams.fine.num_points=4096``; a single stream is
    ``streams=dict(_delete_=True, fine=dict(...))`` (with ``decoder.with_gaussian_attn=False``, checked
    when the detector is built); ``num_layers`` 1/2/4 (see ``configs/ablations/``).

    Args:
        streams (Mapping[str, dict]): stream name -> config, in stream order (paper: ``fine``, 8192
            points from V0, then ``coarse``, 512 points from V2). Per stream: ``level`` (pyramid
            index), ``in_channels``, ``num_points``, ``scale_range`` (s_min, s_max) m, ``layer`` (module
            config), optional ``sampler`` (overrides of :class:`VoxelToGaussianSampler`, e.g.
            ``test_mode='topk'``) and ``head`` (overrides of :class:`GaussianDecodingHead`).
        grid (GridSpec | dict): the voxel grid (the detector fills it in from ``model.grid``).
        num_layers (int): encoder depth (paper: 4).
        embed_dims (int): C (paper: 256).
        num_classes (int): semantic classes including free (nuScenes: 18).
        free_class (int | None): label of free space (nuScenes: 17); Gaussians only predict the
            others, free is 1 - occupancy. None: Gaussians predict all classes.
        img_levels (Sequence[int]): indices of the FPN levels passed to the layers (paper V99: (0,));
            their count is the layers' ``num_levels``.
        use_smsa (bool): interleave :class:`SMSALayer` after every layer (only with > 1 stream).
        smsa (dict | None): :class:`SMSALayer` overrides.
        pos_embed (dict | None): :class:`LaGSFourierPositionalEncoding` overrides.
        splatter (dict | None): :class:`GaussianSplatter` overrides (e.g. ``cutoff``).
        merge (dict | None): :class:`VoxelUNetMerge` overrides.
        loss_semantic (dict | None): :class:`GaussianSemanticLoss` config; None: no auxiliary loss.
        coarse_stream (str | None): name of the stream whose refined features the decoder
            cross-attends to; default: the last stream when there are several, none with one stream.
    """

    def __init__(
        self,
        streams: Mapping[str, dict],
        grid: GridSpec | Mapping,
        num_layers: int = 4,
        embed_dims: int = 256,
        num_classes: int = 18,
        free_class: int | None = 17,
        img_levels: Sequence[int] = (0,),
        use_smsa: bool = True,
        smsa: dict | None = None,
        pos_embed: dict | None = None,
        splatter: dict | None = None,
        merge: dict | None = None,
        loss_semantic: dict | None = None,
        coarse_stream: str | None = None,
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
        if num_layers < 1:
            raise ValueError(f'num_layers must be >= 1, got {num_layers}')
        if free_class is not None and not 0 <= free_class < num_classes:
            raise ValueError(f'free_class={free_class} is not a class in [0, {num_classes})')
        for name, st in streams.items():
            missing = set(STREAM_KEYS) - set(st)
            unknown = set(st) - set(STREAM_KEYS) - set(OPTIONAL_STREAM_KEYS)
            if missing or unknown:
                raise ValueError(
                    f'streams.{name}: missing {sorted(missing)}, unknown {sorted(unknown)} '
                    f'(got keys {sorted(st)})'
                )
        self.grid = GridSpec.coerce(grid)
        self.stream_names = tuple(streams)
        stream_cfgs = list(streams.values())
        num_streams = len(stream_cfgs)
        self.stream_levels = tuple(int(st['level']) for st in stream_cfgs)
        self.img_levels = tuple(img_levels)
        self.num_classes = num_classes
        self.free_class = free_class
        self.embed_dims = embed_dims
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
        self.input_projs = nn.ModuleList(nn.Linear(st['in_channels'], embed_dims) for st in stream_cfgs)
        self.pos_embed = MODELS.build(
            inject_shared(pos_embed, 'LaGSFourierPositionalEncoding', embed_dims=embed_dims, grid=grid)
        )
        # Stream layers are swappable types: only the fine layer serialises points over the grid.
        layer_shared = {'embed_dims': embed_dims, 'num_levels': len(self.img_levels), '?grid': grid}
        self.layers = nn.ModuleList(
            nn.ModuleList(MODELS.build(inject_shared(st['layer'], **layer_shared)) for st in stream_cfgs)
            for _ in range(num_layers)
        )
        self.smsa = None
        if num_streams > 1 and use_smsa:
            self.smsa = nn.ModuleList(
                MODELS.build(
                    inject_shared(
                        smsa, 'SMSALayer', num_streams=num_streams, embed_dims=embed_dims, grid=grid
                    )
                )
                for _ in range(num_layers)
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
        self.merge = MODELS.build(inject_shared(merge, 'VoxelUNetMerge', main_channels=embed_dims))
        self.loss_semantic = None
        if loss_semantic is not None:
            self.loss_semantic = MODELS.build(
                inject_shared(
                    loss_semantic, 'GaussianSemanticLoss', num_classes=num_classes, free_class=free_class
                )
            )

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

        Returns:
            EncoderOutput: V, occupancy (eq. (1)), splatted semantic probabilities, the concatenated
            Gaussians, the refined per-stream queries and, with a coarse stream, its features and
            Gaussian centres for the decoder.
        """
        if len(pyramid) <= max(self.stream_levels):
            raise ValueError(
                f'pyramid has {len(pyramid)} levels, streams need level {max(self.stream_levels)}'
            )
        if len(img_feats) <= max(self.img_levels):
            raise ValueError(f'img_feats has {len(img_feats)} levels, img_levels asks for {self.img_levels}')
        imgs = [img_feats[i] for i in self.img_levels]
        queries, coords, poses = [], [], []
        for s, level in enumerate(self.stream_levels):
            sample = self.samplers[s](pyramid[level], generator=generator)
            queries.append(self.input_projs[s](sample['feats']))
            coords.append(sample['coords'].to(queries[-1].dtype))
            poses.append(self.pos_embed(coords[-1]))
        for lvl, stream_layers in enumerate(self.layers):
            queries = [
                layer(q, p, c, imgs, lidar2img, img_shape)
                for layer, q, p, c in zip(stream_layers, queries, poses, coords)
            ]
            if self.smsa is not None:
                queries = self.smsa[lvl](queries, poses, coords)
        per_stream = [head(q, c) for head, q, c in zip(self.heads, queries, coords)]
        gaussians = Gaussians(
            **{key: torch.cat([g[key] for g in per_stream], 1) for key in GAUSSIAN_KEYS},
            stream_sizes=[q.shape[1] for q in queries],
            stream_names=list(self.stream_names),
        )
        probs = gaussians.semantic_logits.softmax(-1)
        occ, feat = self.splatter(
            gaussians.means,
            gaussians.scales,
            gaussians.rotations,
            gaussians.opacities,
            torch.cat([gaussians.features, probs.to(gaussians.features.dtype)], -1),
        )
        splat_feats, semantic_probs = feat.split([self.embed_dims, probs.shape[-1]], dim=1)
        voxel_feats = self.merge(splat_feats.to(pyramid[0].dtype), pyramid)
        coarse = None if self.coarse_stream is None else self.stream_names.index(self.coarse_stream)
        return EncoderOutput(
            voxel_feats=voxel_feats,
            occupancy=occ,
            semantic_probs=semantic_probs,
            gaussians=gaussians,
            queries=queries,
            coords=coords,
            coarse_feats=None if coarse is None else queries[coarse],
            coarse_means=None if coarse is None else per_stream[coarse]['means'],
        )

    def loss(
        self, encoder_out: EncoderOutput, voxel_semantics: Tensor, mask_camera: Tensor
    ) -> dict[str, Tensor]:
        """Auxiliary Gaussian semantic loss (empty dict when ``loss_semantic`` is None).

        Args:
            encoder_out (EncoderOutput): output of :meth:`forward`.
            voxel_semantics (Tensor): (B, X, Y, Z) long Occ3D labels.
            mask_camera (Tensor): (B, X, Y, Z) bool visible mask.

        Returns:
            dict[str, Tensor]: ``loss_gaussian_sem`` (scalar), weighted.
        """
        if self.loss_semantic is None:
            return {}
        return dict(
            loss_gaussian_sem=self.loss_semantic(
                encoder_out.semantic_probs, encoder_out.occupancy, voxel_semantics, mask_camera
            )
        )


@MODELS.register_module()
class GaussianEncoder(LatentGaussianEncoder):
    """The design's stage name for :class:`LatentGaussianEncoder` (identical behaviour)."""
