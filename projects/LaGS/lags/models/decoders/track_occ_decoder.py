"""Panoptic mask decoder of LaGS (stage 14) and its losses (via the criterion).

The released dual-stream tracking head (:class:`LaGSDualStreamTrackingHead`): a PETR-style query
transformer (as in PF-Track) with an instance stream, to which propagated track queries are simply
prepended, and a semantic stream. After every layer, shared heads predict class logits, a mask
embedding (mask logit of a voxel = embedding . V(x), MaskFormer style) and, for instance queries, a
box whose centre refines the reference point. This module is the detector's interface to it:
reference points in [0, 1] over the grid, boxes in this package's code, the criterion. The inference
merge (stage 18) is :class:`LaGSPanopticFusionHead`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor

from ...structures import GridSpec, PanopticClasses
from ..task_modules.released_box_coder import released_code_to_box_code
from ..utils import inject_shared
from .dual_stream_tracking_head import LaGSDualStreamTrackingHead


@MODELS.register_module()
class TrackOccDecoder(BaseModule):
    """Instance + semantic query decoder over V, image features and coarse Gaussians.

    The parameters are the released head's, under ``head`` (``decoder.head.*``, the converter's
    target for the official ``tracking_head.`` and model-level query keys).

    Args:
        grid: the voxel grid V covers (GridSpec or its config dict; the detector fills it in).
        criterion: config of the matching + losses (``LaGSPanopticCriterion``, the paper's weights in
            ``configs/_base_/models/lags_common.py`` / ``lags_v99.py``); the class lists are filled
            in from this decoder.
        num_instance_queries: learned instance queries (released: 500).
        num_semantic_queries: semantic queries (released: 100).
        num_layers: decoder layers (released: 4), each predicting (deep supervision).
        embed_dims: C of queries, V, image features and Gaussians (released: 256).
        num_heads / ffn_dims / deform_heads / deform_points / dropout: layer sizes (8 / 1024 / 8 / 4 /
            0.1).
        with_gaussian_attn: cross-attend to the coarse Gaussians; False for an encoder without them
            (the COTR and single-stream ablations): the forward then takes no Gaussians.
        num_feature_levels: image feature levels the forward receives (V99: 1, R50: 4).
        thing_classes / stuff_classes / free_label: dataset classes of the instance / semantic logits
            and of free (nuScenes defaults).
        pos_num_feats: sine-encoding channels per axis of query / Gaussian positions (released: 128).
        semantic_classes: dataset class of each semantic-query logit (None: ``stuff_classes``, the
            paper text; the released models: every class, ``free`` included, e.g. nuScenes
            ``tuple(range(18))``).
        learned_query_feats: a learned initial feature per instance query (``head.inst_content``),
            as the released stage 2 (f3); False: zero initial features, as the released stage 1 (f1).
        perspective_embedding: overrides of the head's image 3-D position embedding (released: 64
            depth bins over [1, 61.2] m; the paper text's [1, 45] m lifting range is this option).
        image_level: the image feature level the head reads (V99: 0, R50: 2).
        box_range: the released box code's range [x0, y0, z0, x1, y1, z1] metres (``model.box_range``,
            the detector fills it in), the head's ``pc_range``.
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
        num_feature_levels: int = 1,
        thing_classes: Sequence[int] = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10),
        stuff_classes: Sequence[int] = (0, 11, 12, 13, 14, 15, 16),
        free_label: int = 17,
        pos_num_feats: int = 128,
        semantic_classes: Sequence[int] | None = None,
        learned_query_feats: bool = True,
        perspective_embedding: dict | None = None,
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
        if not 0 <= image_level < num_feature_levels:
            raise ValueError(
                f'image_level {image_level} is not one of the {num_feature_levels} feature levels'
            )
        if box_range is None:
            raise ValueError(
                "TrackOccDecoder needs box_range, the released box code's range: set model.box_range "
                "(the detector hands it to the decoder) or the decoder's box_range"
            )
        self.num_instance_queries = num_instance_queries
        self.num_semantic_queries = num_semantic_queries
        self.num_layers = num_layers
        self.embed_dims = embed_dims
        self.with_gaussian_attn = with_gaussian_attn
        self.num_feature_levels = num_feature_levels
        self.image_level = image_level
        self.classes = PanopticClasses.of(thing_classes, stuff_classes, free_label, semantic_classes)
        criterion_classes = dict(
            thing_classes=self.classes.thing, stuff_classes=self.classes.stuff, free_label=self.classes.free
        )
        if semantic_classes is not None:
            criterion_classes['semantic_classes'] = self.classes.semantic
        self.criterion = MODELS.build(inject_shared(criterion, 'LaGSPanopticCriterion', **criterion_classes))
        self.head = LaGSDualStreamTrackingHead(
            pc_range=tuple(float(v) for v in box_range),
            num_instance_queries=num_instance_queries,
            num_semantic_queries=num_semantic_queries,
            num_instance_classes=self.classes.num_thing,
            num_semantic_classes=self.classes.num_semantic,
            learned_query_feats=learned_query_feats,
            num_layers=num_layers,
            embed_dims=embed_dims,
            in_channels=embed_dims,
            num_heads=num_heads,
            ffn_dims=ffn_dims,
            deform_heads=deform_heads,
            deform_points=deform_points,
            dropout=dropout,
            pos_num_feats=pos_num_feats,
            voxel_range=tuple(self.grid.range),
            perspective_embedding=perspective_embedding,
            with_keypoint_attn=with_gaussian_attn,
        )

    @property
    def thing_classes(self) -> tuple[int, ...]:
        """Dataset class of each instance logit."""
        return self.classes.thing

    @property
    def stuff_classes(self) -> tuple[int, ...]:
        """Dataset class of each stuff class (semantic logits unless ``semantic_classes``)."""
        return self.classes.stuff

    @property
    def semantic_classes(self) -> tuple[int, ...]:
        """Dataset class of each semantic logit (``stuff_classes`` unless configured)."""
        return self.classes.semantic

    @property
    def free_label(self) -> int:
        """The free class."""
        return self.classes.free

    # ------------------------------------------------------------------ frames
    def _grid01_to_pc01(self, points01: Tensor) -> Tensor:
        """[0, 1] over the grid -> [0, 1] over the box range (the head's reference points)."""
        return self.head.box_coder.normalise(self.grid.denormalise(points01))

    def _pc01_to_grid01(self, points01: Tensor) -> Tensor:
        return self.grid.normalise(self.head.box_coder.denormalise(points01))

    def query_pos(self, ref_points01: Tensor) -> Tensor:
        """The head's positional embedding of instance queries at ``ref_points01``.

        Args:
            ref_points01: (..., 3) reference points in [0, 1] over the grid (as the decoder outputs
                them in ``inst_ref_points``).

        Returns:
            (..., C): ``query_embedding(sine(ref in [0, 1] of the box range))``, what the ST-Refiner
            (``PFTrackRefiner``) takes as the queries' position.
        """
        head = self.head
        ref = self._grid01_to_pc01(ref_points01)
        return head.inst_pos_mlp(head.sine_pos(ref).to(head.inst_ref.weight.dtype))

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
            img_feats: per level (B, N, C, H, W) image features; the head reads ``image_level``.
            lidar2img: (B, N, 4, 4) grid-frame points -> augmented-image pixels (u*d, v*d, d, 1)
                (the data's ``grid2img``).
            img_shape: (H_img, W_img) padded image size in pixels.
            gauss_feats: (B, G, C) coarse Gaussian features; gauss_means (B, G, 3) metres. Required
                iff ``with_gaussian_attn``.
            track_queries: (B, Q_t, C) propagated track queries, prepended to the instance queries;
                track_ref_points (B, Q_t, 3) their reference points normalised to [0, 1] over the grid.

        Returns:
            dict with ``layers``: one dict per layer of ``inst_cls_logits`` (B, Q, K_t),
            ``inst_mask_embed`` (B, Q, C), ``inst_boxes`` (B, Q, 10) codes [x, y, z m, log l, log w,
            log h m, sin, cos yaw, vx, vy m/s], ``inst_centre01`` (B, Q, 3) the box centres in [0, 1]
            over the grid, ``sem_cls_logits`` (B, Q_s, K_s), ``sem_mask_embed`` (B, Q_s, C), where
            Q = Q_t + num_instance_queries (tracks first); ``inst_queries`` (B, Q, C) the last layer's
            instance queries and ``inst_ref_points`` (B, Q, 3) their refined, detached reference
            points over the grid (for tracking); ``num_track_queries`` Q_t.
        """
        if volume.dim() != 5 or volume.shape[1] != self.embed_dims:
            raise ValueError(f'volume must be (B, C={self.embed_dims}, X, Y, Z), got {tuple(volume.shape)}')
        bsz = volume.shape[0]
        if lidar2img.shape[0] != bsz:
            raise ValueError(f'lidar2img batch {lidar2img.shape[0]} differs from the volume batch {bsz}')
        if len(img_feats) != self.num_feature_levels:
            raise ValueError(
                f'TrackOccDecoder was built for {self.num_feature_levels} image feature levels, '
                f'got {len(img_feats)}'
            )
        if self.with_gaussian_attn and (gauss_feats is None or gauss_means is None):
            raise ValueError(
                'TrackOccDecoder(with_gaussian_attn=True) cross-attends to the coarse Gaussians: pass '
                'gauss_feats and gauss_means'
            )
        head = self.head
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
            volume=volume,
            inst_queries=out['inst_queries'],
            inst_ref_points=self._pc01_to_grid01(out['inst_ref_points']).detach(),
            num_track_queries=num_track,
        )

    # ------------------------------------------------------------------ training
    def loss(
        self,
        outputs: dict,
        batch_data_samples: Sequence,
        track_gt_ids: list[Tensor] | None = None,
    ):
        """Deep-supervised losses of all layers (see ``LaGSPanopticCriterion``).

        Args:
            outputs: the forward's result (its ``volume`` (B, C, X, Y, Z) is the V the masks read).
            batch_data_samples: B ``Det3DDataSample`` with the panoptic GT in the grid frame
                (``LaGSLoadOccPanopticGT``, ``LaGSGridFrame``, ``LaGSPackOccInputs``).
            track_gt_ids: per sample (Q_t,) the GT instance id each prepended track query keeps
                (``NO_GT``: a negative), for the ``num_track_queries`` of ``outputs``.

        Returns:
            ``LaGSCriterionResult``: the losses and the last layer's assignment.
        """
        volume = outputs['volume']
        if track_gt_ids is not None:
            n_t = outputs['num_track_queries']
            bad = [tuple(t.shape) for t in track_gt_ids if t.shape != (n_t,)]
            if bad or len(track_gt_ids) != volume.shape[0]:
                raise ValueError(
                    f'track_gt_ids must be {volume.shape[0]} tensors of shape ({n_t},) '
                    f'(one id per track query), got {[tuple(t.shape) for t in track_gt_ids]}'
                )
        return self.criterion(outputs['layers'], volume, batch_data_samples, track_gt_ids)
