"""Panoptic mask decoder of LaGS (stage 14) and its losses (via the criterion).

A PETR-style query transformer (as in PF-Track) with two query streams: detection (thing) queries,
to which propagated track queries are simply prepended, and semantic (stuff) queries. After every
layer, shared heads predict class logits, a mask embedding (mask logit of a voxel = embedding . V(x),
MaskFormer style) and, for detection queries, a box; the box centre refines the reference point of
the next layer (detached, as in Deformable DETR's iterative refinement). The inference merge
(stage 18) is :class:`LaGSPanopticFusionHead`.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence

import torch
from mmdet.models.layers import MLP, inverse_sigmoid
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule, bias_init_with_prob
from torch import Tensor, nn

from ...structures import GridSpec, PanopticClasses
from ..layers.positional_encodings import sine_encoding
from ..task_modules.box_coder_3d import BOX_CODE_SIZE
from ..task_modules.released_box_coder import released_code_to_box_code
from ..utils import inject_shared
from .dual_stream_tracking_head import LaGSDualStreamTrackingHead


@MODELS.register_module()
class TrackOccDecoder(BaseModule):
    """Detection + semantic query decoder over V, image features and coarse Gaussians.

    Args:
        num_instance_queries: learned detection queries (paper: 500).
        num_semantic_queries: semantic queries (paper: 100).
        num_layers: decoder layers (paper: 4), each predicting (deep supervision).
        embed_dims: C of queries, V, image features and Gaussians (paper: 256).
        num_heads / ffn_dims / deform_heads / deform_points / dropout: layer sizes (8 / 1024 / 8 / 4).
        with_gaussian_attn: cross-attend to coarse Gaussians (hierarchical encoder); when False the
            forward takes no Gaussians (COTR or single-stream variants).
        share_stream_layers: one set of layer weights for both streams instead of one per stream.
        num_feature_levels: image feature levels the forward receives (a learned level embedding each).
        thing_classes / stuff_classes / free_label: dataset classes of the instance / semantic logits
            and of free (nuScenes defaults).
        grid: the voxel grid V covers (GridSpec or its config dict; the detector fills it in).
        pos_num_feats: sine-encoding channels per axis of query / Gaussian positions.
        mask_head_layers: MLP depth of the mask-embedding heads.
        position_embedding: config of the image 3D position embedding; ``embed_dims`` is filled in and
            ``position_range`` defaults to the grid's range.
        criterion: config of the matching + losses (``LaGSPanopticCriterion``, the paper's weights in
            ``configs/_base_/models/lags_v99.py``); the class lists are filled in from this decoder.
        semantic_classes: dataset class of each semantic-query logit (None: ``stuff_classes``; the
            released models: every class, ``free`` included, e.g. nuScenes ``tuple(range(18))``).
        released_head: None (this decoder's own design) or the extra config of the released LaGS
            architecture, :class:`LaGSDualStreamTrackingHead` (e.g. ``dict(learned_query_feats=False)``
            for stage 1, ``pc_range``, ``perspective_embedding``); its sizes come from this decoder's
            arguments and the volume range from ``grid``. The interface stays the same: reference points
            in and out are [0, 1] over the grid, boxes are this package's codes.
        image_level: the image feature level the released head reads (V99: 0, R50: 2); unused otherwise.
        box_range: the released box code's range (``model.box_range``, the detector fills it in), given
            to the released head as its ``pc_range``; None: the head's config gives ``pc_range``.
    """

    def __init__(
        self,
        grid: GridSpec | Mapping,
        criterion: dict,
        num_instance_queries: int = 500,
        num_semantic_queries: int = 100,
        num_layers: int = 4,
        embed_dims: int = 256,
        num_heads: int = 8,
        ffn_dims: int = 1024,
        deform_heads: int = 8,
        deform_points: int = 4,
        dropout: float = 0.1,
        with_gaussian_attn: bool = True,
        share_stream_layers: bool = False,
        num_feature_levels: int = 1,
        thing_classes: Sequence[int] = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10),
        stuff_classes: Sequence[int] = (0, 11, 12, 13, 14, 15, 16),
        free_label: int = 17,
        pos_num_feats: int = 128,
        mask_head_layers: int = 3,
        position_embedding: dict | None = None,
        semantic_classes: Sequence[int] | None = None,
        released_head: dict | None = None,
        image_level: int = 0,
        box_range: Sequence[float] | None = None,
        init_cfg: dict | None = None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        self.grid = GridSpec.coerce(grid)
        if num_layers < 1 or num_instance_queries < 0 or num_semantic_queries < 1:
            raise ValueError(
                f'need num_layers >= 1 (got {num_layers}), num_instance_queries >= 0 (got '
                f'{num_instance_queries}), num_semantic_queries >= 1 (got {num_semantic_queries})'
            )
        self.num_instance_queries = num_instance_queries
        self.num_semantic_queries = num_semantic_queries
        self.num_layers = num_layers
        self.embed_dims = embed_dims
        self.with_gaussian_attn = with_gaussian_attn
        self.num_feature_levels = num_feature_levels
        self.classes = PanopticClasses.of(thing_classes, stuff_classes, free_label, semantic_classes)
        self.released = released_head is not None
        if not 0 <= image_level < num_feature_levels:
            raise ValueError(
                f'image_level {image_level} is not one of the {num_feature_levels} feature levels'
            )
        self.image_level = image_level
        criterion_classes = dict(
            thing_classes=self.classes.thing, stuff_classes=self.classes.stuff, free_label=self.classes.free
        )
        if semantic_classes is not None:
            criterion_classes['semantic_classes'] = self.classes.semantic
        self.criterion = MODELS.build(inject_shared(criterion, 'LaGSPanopticCriterion', **criterion_classes))
        if self.released:
            self.head = MODELS.build(
                inject_shared(
                    released_head,
                    'LaGSDualStreamTrackingHead',
                    num_instance_queries=num_instance_queries,
                    num_semantic_queries=num_semantic_queries,
                    num_instance_classes=self.classes.num_thing,
                    num_semantic_classes=self.classes.num_semantic,
                    num_layers=num_layers,
                    embed_dims=embed_dims,
                    num_heads=num_heads,
                    ffn_dims=ffn_dims,
                    deform_heads=deform_heads,
                    deform_points=deform_points,
                    dropout=dropout,
                    in_channels=embed_dims,
                    pos_num_feats=pos_num_feats,
                    voxel_range=tuple(self.grid.range),
                    with_keypoint_attn=with_gaussian_attn,
                    **({} if box_range is None else dict(pc_range=tuple(float(v) for v in box_range))),
                )
            )
            return

        # Learned queries: content + reference point (stored as logits, sigmoid -> [0, 1] grid coords).
        self.inst_content = nn.Embedding(num_instance_queries, embed_dims)
        self.inst_ref = nn.Embedding(num_instance_queries, 3)
        self.sem_content = nn.Embedding(num_semantic_queries, embed_dims)
        self.sem_ref = nn.Embedding(num_semantic_queries, 3)
        self.pos_mlp = MLP(3 * pos_num_feats, embed_dims, embed_dims, 2)
        self.pos_num_feats = pos_num_feats
        self.level_embed = nn.Embedding(num_feature_levels, embed_dims)
        # PETR's depth range is its own setting; it covers the grid unless the config says otherwise.
        pe_cfg = copy.deepcopy(dict(position_embedding or {}))
        pe_cfg.setdefault('position_range', self.grid.range)
        self.img_position_embedding = MODELS.build(
            inject_shared(pe_cfg, 'LaGSPETRPositionEmbedding3D', embed_dims=embed_dims)
        )

        layer_cfg = dict(
            type='TrackOccDecoderLayer',
            embed_dims=embed_dims,
            num_heads=num_heads,
            ffn_dims=ffn_dims,
            deform_heads=deform_heads,
            deform_points=deform_points,
            with_gaussian_attn=with_gaussian_attn,
            dropout=dropout,
        )
        self.inst_layers = nn.ModuleList([MODELS.build(layer_cfg) for _ in range(num_layers)])
        self.sem_layers = (
            self.inst_layers
            if share_stream_layers
            else nn.ModuleList([MODELS.build(layer_cfg) for _ in range(num_layers)])
        )

        # Heads, shared by all layers (Mask2Former style).
        self.inst_cls_head = nn.Linear(embed_dims, self.classes.num_thing)
        self.sem_cls_head = nn.Linear(embed_dims, self.classes.num_semantic)
        self.inst_mask_head = MLP(embed_dims, embed_dims, embed_dims, mask_head_layers)
        self.sem_mask_head = MLP(embed_dims, embed_dims, embed_dims, mask_head_layers)
        self.box_head = MLP(embed_dims, embed_dims, BOX_CODE_SIZE, 3)

    @property
    def thing_classes(self) -> tuple[int, ...]:
        """Dataset class of each instance logit."""
        return self.classes.thing

    @property
    def stuff_classes(self) -> tuple[int, ...]:
        """Dataset class of each semantic logit."""
        return self.classes.stuff

    @property
    def semantic_classes(self) -> tuple[int, ...]:
        """Dataset class of each semantic logit (``stuff_classes`` unless configured)."""
        return self.classes.semantic

    @property
    def free_label(self) -> int:
        """The free class (no logit: no mask fires)."""
        return self.classes.free

    def init_weights(self) -> None:
        super().init_weights()
        if self.released:
            return
        nn.init.uniform_(self.inst_ref.weight, -3.0, 3.0)  # sigmoid -> spread over the grid
        nn.init.uniform_(self.sem_ref.weight, -3.0, 3.0)
        prior = bias_init_with_prob(0.01)  # focal-loss prior: background probability 0.99 at the start
        nn.init.constant_(self.inst_cls_head.bias, prior)
        nn.init.constant_(self.sem_cls_head.bias, prior)

    # ------------------------------------------------------------------ helpers
    def _pos(self, points01: Tensor) -> Tensor:
        """(B, P, 3) normalised points -> (B, P, C) positional embedding."""
        return self.pos_mlp(sine_encoding(points01, self.pos_num_feats).to(self.inst_content.weight.dtype))

    def _image_tokens(
        self, img_feats: Sequence[Tensor], lidar2img: Tensor, img_shape: tuple[int, int]
    ) -> tuple[Tensor, Tensor]:
        """Flattens all cameras and levels into tokens (B, L, C) and their 3D embeddings (B, L, C)."""
        if len(img_feats) != self.num_feature_levels:
            raise ValueError(
                f'TrackOccDecoder was built for {self.num_feature_levels} image feature levels, '
                f'got {len(img_feats)}'
            )
        tokens, pos = [], []
        for lvl, feat in enumerate(img_feats):
            if feat.dim() != 5 or feat.shape[2] != self.embed_dims or feat.shape[:2] != lidar2img.shape[:2]:
                raise ValueError(
                    f'img_feats[{lvl}] must be (B, N, C={self.embed_dims}, H, W) with (B, N) = '
                    f'{tuple(lidar2img.shape[:2])} of lidar2img, got {tuple(feat.shape)}'
                )
            bsz, ncam, chans, h, w = feat.shape
            pe = self.img_position_embedding((h, w), lidar2img, img_shape).to(feat.dtype)
            tokens.append(feat.permute(0, 1, 3, 4, 2).reshape(bsz, ncam * h * w, chans))
            pos.append(
                pe.permute(0, 1, 3, 4, 2).reshape(bsz, ncam * h * w, chans) + self.level_embed.weight[lvl]
            )
        return torch.cat(tokens, 1), torch.cat(pos, 1)

    def _predict_heads(self, inst: Tensor, inst_ref: Tensor, sem: Tensor) -> dict:
        raw = self.box_head(inst)
        centre01 = (raw[..., :3] + inverse_sigmoid(inst_ref)).sigmoid()
        centre = self.grid.min_tensor(centre01.device) + centre01 * self.grid.size_tensor(centre01.device)
        return dict(
            inst_cls_logits=self.inst_cls_head(inst),
            inst_mask_embed=self.inst_mask_head(inst),
            inst_boxes=torch.cat([centre.to(raw.dtype), raw[..., 3:]], -1),
            inst_centre01=centre01,
            sem_cls_logits=self.sem_cls_head(sem),
            sem_mask_embed=self.sem_mask_head(sem),
        )

    @staticmethod
    def mask_logits(mask_embed: Tensor, volume: Tensor) -> Tensor:
        """Mask logits of every voxel: (B, Q, C) . (B, C, X, Y, Z) -> (B, Q, X, Y, Z)."""
        return torch.einsum('bqc,bcxyz->bqxyz', mask_embed, volume)

    # ------------------------------------------------------------------ forward
    def forward(
        self,
        volume: Tensor,
        img_feats: Sequence[Tensor],
        lidar2img: Tensor,
        img_shape: tuple[int, int],
        gauss_feats: Tensor | None = None,
        gauss_means: Tensor | None = None,
        track_queries: Tensor | None = None,
        track_ref_points: Tensor | None = None,
    ) -> dict:
        """Decodes the queries.

        Args:
            volume: (B, C, X, Y, Z) final voxel features V over the grid.
            img_feats: per level (B, N, C, H, W) image features.
            lidar2img: (B, N, 4, 4) grid-frame points -> augmented-image pixels (u*d, v*d, d, 1)
                (the data's ``grid2img``).
            img_shape: (H_img, W_img) padded image size in pixels.
            gauss_feats: (B, G, C) coarse Gaussian features; gauss_means (B, G, 3) metres. Required
                iff ``with_gaussian_attn``.
            track_queries: (B, Q_t, C) propagated track queries, prepended to the detection queries;
                track_ref_points (B, Q_t, 3) their reference points normalised to [0, 1] over the grid.

        Returns:
            dict with ``layers``: one dict per layer of ``inst_cls_logits`` (B, Q, K_t),
            ``inst_mask_embed`` (B, Q, C), ``inst_boxes`` (B, Q, 10) codes [x, y, z m, log l, log w,
            log h m, sin, cos yaw, vx, vy m/s], ``inst_centre01`` (B, Q, 3), ``sem_cls_logits``
            (B, Q_s, K_s), ``sem_mask_embed`` (B, Q_s, C), where Q = Q_t + num_instance_queries (tracks
            first); ``inst_queries`` (B, Q, C) the last layer's detection queries and
            ``inst_ref_points`` (B, Q, 3) their refined, detached reference points (for tracking);
            ``num_track_queries`` Q_t.
        """
        if volume.dim() != 5 or volume.shape[1] != self.embed_dims:
            raise ValueError(f'volume must be (B, C={self.embed_dims}, X, Y, Z), got {tuple(volume.shape)}')
        bsz = volume.shape[0]
        if lidar2img.shape[0] != bsz:
            raise ValueError(f'lidar2img batch {lidar2img.shape[0]} differs from the volume batch {bsz}')
        if self.released:
            return self._forward_released(
                volume,
                img_feats,
                lidar2img,
                img_shape,
                gauss_feats,
                gauss_means,
                track_queries,
                track_ref_points,
            )
        img_tokens, img_pos = self._image_tokens(img_feats, lidar2img, img_shape)

        gauss_pos = None
        if self.with_gaussian_attn:
            if gauss_feats is None or gauss_means is None:
                raise ValueError('TrackOccDecoder(with_gaussian_attn=True) needs gauss_feats and gauss_means')
            if gauss_feats.shape[:2] != gauss_means.shape[:2] or gauss_means.shape[-1] != 3:
                raise ValueError(
                    f'gauss_feats {tuple(gauss_feats.shape)} and gauss_means {tuple(gauss_means.shape)} '
                    'must be (B, G, C) and (B, G, 3)'
                )
            gauss_pos = self._pos(self.grid.normalise(gauss_means.float()).clamp(0.0, 1.0))

        inst = self.inst_content.weight[None].expand(bsz, -1, -1)
        inst_ref = self.inst_ref.weight.sigmoid()[None].expand(bsz, -1, -1)
        num_track = 0
        if track_queries is not None:
            if track_ref_points is None or track_ref_points.shape != (*track_queries.shape[:2], 3):
                raise ValueError(
                    f'track_ref_points must be (B, Q_t, 3) for track_queries {tuple(track_queries.shape)}, '
                    f'got {None if track_ref_points is None else tuple(track_ref_points.shape)}'
                )
            num_track = track_queries.shape[1]
            inst = torch.cat([track_queries.to(inst.dtype), inst], 1)
            inst_ref = torch.cat([track_ref_points.to(inst_ref.dtype).clamp(0.0, 1.0), inst_ref], 1)
        sem = self.sem_content.weight[None].expand(bsz, -1, -1)
        sem_ref = self.sem_ref.weight.sigmoid()[None].expand(bsz, -1, -1)
        sem_pos = self._pos(sem_ref)

        layers = []
        for inst_layer, sem_layer in zip(self.inst_layers, self.sem_layers):
            inst_pos = self._pos(inst_ref)
            # Both streams read each other as they entered the layer (symmetric update).
            new_inst = inst_layer(
                inst, inst_pos, inst_ref, sem, sem_pos, img_tokens, img_pos, volume, gauss_feats, gauss_pos
            )
            sem = sem_layer(
                sem, sem_pos, sem_ref, inst, inst_pos, img_tokens, img_pos, volume, gauss_feats, gauss_pos
            )
            inst = new_inst
            pred = self._predict_heads(inst, inst_ref, sem)
            layers.append(pred)
            inst_ref = pred['inst_centre01'].detach()
        return dict(layers=layers, inst_queries=inst, inst_ref_points=inst_ref, num_track_queries=num_track)

    def _grid01_to_pc01(self, points01: Tensor) -> Tensor:
        return self.head.box_coder.normalise(self.grid.denormalise(points01))

    def _pc01_to_grid01(self, points01: Tensor) -> Tensor:
        return self.grid.normalise(self.head.box_coder.denormalise(points01))

    def query_pos(self, ref_points01: Tensor) -> Tensor:
        """The released head's positional embedding of instance queries at ``ref_points01``.

        Args:
            ref_points01: (..., 3) reference points in [0, 1] over the grid (as the decoder outputs
                them in ``inst_ref_points``).

        Returns:
            (..., C): ``query_embedding(sine(ref in [0, 1] of pc_range))``, what the released
            ST-Refiner takes as the queries' position (``PFTrackRefiner(variant='released')``).
        """
        if not self.released:
            raise RuntimeError('TrackOccDecoder.query_pos needs the released head (released_head=dict(...))')
        head: LaGSDualStreamTrackingHead = self.head
        ref = self._grid01_to_pc01(ref_points01)
        return head.inst_pos_mlp(head.sine_pos(ref).to(head.inst_ref.weight.dtype))

    def _forward_released(
        self,
        volume: Tensor,
        img_feats: Sequence[Tensor],
        lidar2img: Tensor,
        img_shape: tuple[int, int],
        gauss_feats: Tensor | None,
        gauss_means: Tensor | None,
        track_queries: Tensor | None,
        track_ref_points: Tensor | None,
    ) -> dict:
        """The forward with the released head; same inputs and outputs as :meth:`forward`."""
        head: LaGSDualStreamTrackingHead = self.head
        if len(img_feats) != self.num_feature_levels:
            raise ValueError(
                f'TrackOccDecoder was built for {self.num_feature_levels} image feature levels, '
                f'got {len(img_feats)}'
            )
        if self.with_gaussian_attn and (gauss_feats is None or gauss_means is None):
            raise ValueError(
                'the released head cross-attends to the coarse Gaussians: pass gauss_feats/means'
            )
        bsz = volume.shape[0]
        feats, pos, ref = (t[None].expand(bsz, -1, -1) for t in head.initial_instance_queries())
        num_track = 0
        if track_queries is not None:
            if track_ref_points is None or track_ref_points.shape != (*track_queries.shape[:2], 3):
                raise ValueError(
                    f'track_ref_points must be (B, Q_t, 3) for track_queries {tuple(track_queries.shape)}, '
                    f'got {None if track_ref_points is None else tuple(track_ref_points.shape)}'
                )
            num_track = track_queries.shape[1]
            track_ref = self._grid01_to_pc01(track_ref_points.to(ref.dtype))
            track_pos = head.inst_pos_mlp(head.sine_pos(track_ref).to(pos.dtype))
            feats = torch.cat([track_queries.to(feats.dtype), feats], 1)
            pos = torch.cat([track_pos, pos], 1)
            ref = torch.cat([track_ref, ref], 1)
        geometry_dtype = torch.promote_types(lidar2img.dtype, torch.float32)
        out = head(
            img_feats=img_feats[self.image_level],
            volume=volume,
            img2lidar=torch.linalg.inv(lidar2img.to(geometry_dtype)),
            img_shape=img_shape,
            keypoint_feats=gauss_feats if self.with_gaussian_attn else None,
            keypoint_coords01=(
                self.grid.normalise(gauss_means.to(geometry_dtype)).to(gauss_feats.dtype)
                if self.with_gaussian_attn
                else None
            ),
            inst_feats=feats,
            inst_pos=pos,
            inst_ref01=ref,
        )
        boxes = released_code_to_box_code(out['box_code'])
        centre01 = self.grid.normalise(boxes[..., :3])
        layers = [
            dict(
                inst_cls_logits=out['inst_cls_logits'][:, i],
                inst_mask_embed=out['inst_mask_embed'][:, i],
                inst_boxes=boxes[:, i],
                inst_centre01=centre01[:, i],
                sem_cls_logits=out['sem_cls_logits'][:, i],
                sem_mask_embed=out['sem_mask_embed'][:, i],
            )
            for i in range(self.num_layers)
        ]
        return dict(
            layers=layers,
            inst_queries=out['inst_queries'],
            inst_ref_points=self._pc01_to_grid01(out['inst_ref_points']).detach(),
            num_track_queries=num_track,
        )

    # ------------------------------------------------------------------ training
    def loss(
        self,
        outputs: dict,
        volume: Tensor,
        batch_data_samples: Sequence,
        track_gt_ids: list[Tensor] | None = None,
    ):
        """Deep-supervised losses of all layers (see ``LaGSPanopticCriterion``).

        Args:
            outputs: the forward's result.
            volume: (B, C, X, Y, Z) the V the forward saw.
            batch_data_samples: B ``Det3DDataSample`` with the panoptic GT in the grid frame
                (``LaGSLoadOccPanopticGT``, ``LaGSGridFrame``, ``LaGSPackOccInputs``).
            track_gt_ids: per sample (Q_t,) the GT instance id each prepended track query keeps
                (``NO_GT``: a negative), for the ``num_track_queries`` of ``outputs``.

        Returns:
            ``LaGSCriterionResult``: the losses and the last layer's assignment.
        """
        if track_gt_ids is not None:
            n_t = outputs['num_track_queries']
            bad = [tuple(t.shape) for t in track_gt_ids if t.shape != (n_t,)]
            if bad or len(track_gt_ids) != volume.shape[0]:
                raise ValueError(
                    f'track_gt_ids must be {volume.shape[0]} tensors of shape ({n_t},) '
                    f'(one id per track query), got {[tuple(t.shape) for t in track_gt_ids]}'
                )
        return self.criterion(outputs['layers'], volume, batch_data_samples, track_gt_ids)
