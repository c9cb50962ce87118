"""The released LaGS tracking head: a dual-stream (semantic + instance) query decoder (stage 14).

Layout of this package: voxel volumes are (B, C, X, Y, Z); the released model stores (B, C, Z, Y, X).
Reference points of the instance queries are normalised to [0, 1] over ``pc_range`` (the box range);
for the 3-D deformable attention they are re-normalised over ``voxel_range`` (the volume) and clamped.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from mmdet.models.layers import MLP
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule, bias_init_with_prob
from torch import Tensor, nn

from ..layers.positional_encodings import (
    LaGSMultiViewSineEmbedding,
    LaGSPETRPositionEmbedding3D,
    image_padding_mask,
    sine_encoding,
)
from ..layers.query_mlp import LaGSQueryMLP
from ..task_modules.released_box_coder import RELEASED_CODE_SIZE, ReleasedBoxCoder
from .track_occ_decoder_layer import TrackOccDecoderLayer


@MODELS.register_module()
class LaGSDualStreamTrackingHead(BaseModule):
    """Released-architecture tracking head, with the model-level instance query parameters.

    Per layer the semantic stream runs (self-attn, image cross-attn, voxel deformable attn, keypoint
    cross-attn, cross-attn to the instance stream, FFN), then the instance stream the same with
    cross-attn to the *already updated* semantic stream. All blocks are post-norm. Every layer's
    queries are decoded by shared heads.

    Args:
        num_instance_queries: learned instance queries (released: 500).
        num_semantic_queries: semantic queries (released: 100).
        num_instance_classes: instance logits (nuScenes 10, Waymo 3).
        num_semantic_classes: semantic logits; the semantic queries classify over ALL dataset classes
            (nuScenes 18, Waymo 16), index = dataset label.
        learned_query_feats: a learned initial feature per instance query (stage 2 / f3); without it
            (stage 1 / f1) the initial features are zeros.
        num_layers / embed_dims / num_heads / ffn_dims / deform_heads / deform_points / dropout:
            decoder sizes (4 / 256 / 8 / 1024 / 8 / 4 / 0.1).
        in_channels: image feature channels before ``input_proj``.
        pos_num_feats: sine channels per axis of query / keypoint positions (128).
        pos_axis_order: axis order of the 3-D sine encodings ((y, x, z) = (1, 0, 2) released).
        head_hidden_layers: hidden layers of the prediction MLPs (2).
        pc_range: the box range (metres, min xyz, max xyz) of the released box code
            (:class:`~lags.models.task_modules.ReleasedBoxCoder`); no default: the decoder hands it
            ``model.box_range``.
        voxel_range: range the volume covers.
        clamp_voxel_reference_points: clamp the volume-normalised references to the volume.
        perspective_embedding: config of the image 3-D (perspective) position embedding.
        cls_prior_prob: initial foreground probability of the class logits (focal-loss prior).
        with_keypoint_attn: cross-attend to the coarse Gaussians (keypoints); False for an encoder
            without Gaussians (the COTR ablation), which drops that block and ``keypoint_pos_mlp``.
    """

    def __init__(
        self,
        pc_range: Sequence[float],
        num_instance_queries: int = 500,
        num_semantic_queries: int = 100,
        num_instance_classes: int = 10,
        num_semantic_classes: int = 18,
        learned_query_feats: bool = True,
        num_layers: int = 4,
        embed_dims: int = 256,
        in_channels: int = 256,
        num_heads: int = 8,
        ffn_dims: int = 1024,
        deform_heads: int = 8,
        deform_points: int = 4,
        dropout: float = 0.1,
        pos_num_feats: int = 128,
        pos_axis_order: Sequence[int] = (1, 0, 2),
        head_hidden_layers: int = 2,
        voxel_range: Sequence[float] = (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4),
        clamp_voxel_reference_points: bool = True,
        perspective_embedding: dict | None = None,
        cls_prior_prob: float = 0.01,
        with_keypoint_attn: bool = True,
        init_cfg: dict | None = None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        if len(voxel_range) != 6:
            raise ValueError(f'voxel_range must have 6 values (min xyz, max xyz), got {voxel_range}')
        self.box_coder = ReleasedBoxCoder(pc_range)
        self.embed_dims = embed_dims
        self.num_layers = num_layers
        self.num_semantic_classes = num_semantic_classes
        self.pos_num_feats = pos_num_feats
        self.pos_axis_order = tuple(pos_axis_order)
        self.pc_range = self.box_coder.box_range
        self.voxel_range = tuple(float(v) for v in voxel_range)
        self.clamp_voxel_reference_points = clamp_voxel_reference_points
        self.cls_prior_prob = cls_prior_prob

        # Instance queries (model level in the released checkpoint).
        self.inst_ref = nn.Embedding(num_instance_queries, 3)  # [0, 1] over pc_range, no sigmoid
        self.inst_pos_mlp = MLP(3 * pos_num_feats, embed_dims, embed_dims, 2)
        self.inst_content = nn.Embedding(num_instance_queries, embed_dims) if learned_query_feats else None
        # Semantic queries.
        self.sem_content = nn.Embedding(num_semantic_queries, embed_dims)
        self.sem_pos = nn.Embedding(num_semantic_queries, embed_dims)
        self.sem_ref = nn.Embedding(num_semantic_queries, 3)  # [0, 1] over pc_range, no sigmoid

        pe_cfg = dict(
            type='LaGSPETRPositionEmbedding3D',
            depth_num=64,
            depth_start=1.0,
            depth_max=61.2,
            position_range=(-61.2, -61.2, -10.0, 61.2, 61.2, 10.0),
            pixel_offset=0.0,
            clamp_normalised=False,
        )
        pe_cfg.update(perspective_embedding or {})
        pe_cfg['embed_dims'] = embed_dims
        self.img_perspective_embedding: LaGSPETRPositionEmbedding3D = MODELS.build(pe_cfg)
        self.img_sine_embedding = LaGSMultiViewSineEmbedding(embed_dims, num_feats=pos_num_feats)
        self.with_keypoint_attn = with_keypoint_attn
        self.keypoint_pos_mlp = (
            MLP(3 * pos_num_feats, embed_dims, embed_dims, 2) if with_keypoint_attn else None
        )
        self.input_proj = nn.Conv2d(in_channels, embed_dims, kernel_size=1)

        def stream() -> nn.ModuleList:
            sizes = (embed_dims, num_heads, ffn_dims, deform_heads, deform_points)
            return nn.ModuleList(
                TrackOccDecoderLayer(*sizes, with_gaussian_attn=with_keypoint_attn, dropout=dropout)
                for _ in range(num_layers)
            )

        self.sem_layers = stream()
        self.inst_layers = stream()

        self.inst_mask_head = LaGSQueryMLP(embed_dims, embed_dims, head_hidden_layers)
        self.sem_mask_head = LaGSQueryMLP(embed_dims, embed_dims, head_hidden_layers)
        self.inst_cls_head = LaGSQueryMLP(embed_dims, num_instance_classes, head_hidden_layers, True)
        self.sem_cls_head = LaGSQueryMLP(embed_dims, num_semantic_classes, head_hidden_layers, True)
        self.box_head = LaGSQueryMLP(embed_dims, RELEASED_CODE_SIZE, head_hidden_layers)

    def init_weights(self) -> None:
        """The released initialisation: Xavier-uniform weights and zero biases for every decoder-layer
        module with a matrix weight (this also resets the deformable offsets' direction prior, as the
        released code does), reference points uniform in [0, 1], zero initial instance features and the
        focal-loss prior (0.01) on the class logits."""
        super().init_weights()
        for layers in (self.sem_layers, self.inst_layers):
            for module in layers.modules():
                weight = getattr(module, 'weight', None)
                if isinstance(weight, Tensor) and weight.dim() > 1:
                    nn.init.xavier_uniform_(weight)
                    if getattr(module, 'bias', None) is not None:
                        nn.init.zeros_(module.bias)
        nn.init.uniform_(self.inst_ref.weight, 0.0, 1.0)
        nn.init.uniform_(self.sem_ref.weight, 0.0, 1.0)
        if self.inst_content is not None:
            nn.init.zeros_(self.inst_content.weight)
        prior = bias_init_with_prob(self.cls_prior_prob)
        nn.init.constant_(self.inst_cls_head[-1].bias, prior)
        nn.init.constant_(self.sem_cls_head[-1].bias, prior)

    # ------------------------------------------------------------------ helpers
    def sine_pos(self, points01: Tensor) -> Tensor:
        """(..., 3) [0, 1] points -> (..., 3 * pos_num_feats) sine encoding (released axis order)."""
        return sine_encoding(points01, self.pos_num_feats, axis_order=self.pos_axis_order)

    def initial_instance_queries(self) -> tuple[Tensor, Tensor, Tensor]:
        """The learned instance queries: features (Q, C) (zeros without ``learned_query_feats``),
        positional embeddings (Q, C) and reference points (Q, 3) in [0, 1] of ``pc_range``."""
        ref = self.inst_ref.weight
        pos = self.inst_pos_mlp(self.sine_pos(ref).to(ref.dtype))
        feats = torch.zeros_like(pos) if self.inst_content is None else self.inst_content.weight
        return feats, pos, ref

    def voxel_reference(self, ref01: Tensor) -> Tensor:
        """[0, 1] of ``pc_range`` -> [0, 1] of ``voxel_range`` (clamped when configured)."""
        vx_min, vx_max = ref01.new_tensor(self.voxel_range[:3]), ref01.new_tensor(self.voxel_range[3:])
        metres = self.box_coder.denormalise(ref01)
        out = (metres - vx_min) / (vx_max - vx_min)
        return out.clamp(0.0, 1.0) if self.clamp_voxel_reference_points else out

    @staticmethod
    def padding_mask(
        feat_shape: tuple[int, int, int, int], img_shape: tuple[int, int], img_padding: Sequence[int], device
    ) -> Tensor:
        """(B, N, h, w) bool, True on padded cells: the image mask (padding ``(left, right, top,
        bottom)`` pixels) resized to the feature grid by nearest neighbour."""
        bsz, ncam, h, w = feat_shape
        return image_padding_mask((h, w), img_shape, img_padding, device).expand(bsz, ncam, h, w)

    def image_embedding(
        self, img_feats: Tensor, img2lidar: Tensor, img_shape: tuple[int, int], padding: Tensor
    ) -> Tensor:
        """(B, N, C, h, w) key position embedding of the image tokens (perspective + sine)."""
        h, w = img_feats.shape[-2:]
        lidar2img = torch.linalg.inv(img2lidar)
        pe = self.img_perspective_embedding((h, w), lidar2img, img_shape, img2lidar=img2lidar)
        return pe.to(img_feats.dtype) + self.img_sine_embedding(padding).to(img_feats.dtype)

    # ------------------------------------------------------------------ forward
    def forward(
        self,
        img_feats: Tensor,
        volume: Tensor,
        img2lidar: Tensor,
        img_shape: tuple[int, int],
        keypoint_feats: Tensor | None,
        keypoint_coords01: Tensor | None,
        inst_feats: Tensor | None = None,
        inst_pos: Tensor | None = None,
        inst_ref01: Tensor | None = None,
        img_padding: Sequence[int] = (0, 0, 0, 0),
        trace: dict | None = None,
    ) -> dict:
        """Decodes the semantic and instance queries.

        Args:
            img_feats: (B, N, C_in, h, w) image features (one level).
            volume: (B, C, X, Y, Z) fused voxel features covering ``voxel_range``.
            img2lidar: (B, N, 4, 4) augmented-image (u*d, v*d, d, 1) -> ego/grid frame.
            img_shape: (H, W) input image size in pixels; img_padding (left, right, top, bottom) pixels.
            keypoint_feats: (B, G, C) coarse Gaussian features; keypoint_coords01 (B, G, 3) their
                centres in [0, 1] of ``voxel_range`` (x, y, z); both None without ``with_keypoint_attn``
                (a dense encoder such as COTR has no Gaussians).
            inst_feats / inst_pos / inst_ref01: (B, Q, C) / (B, Q, C) / (B, Q, 3) instance (track)
                queries, references in [0, 1] of ``pc_range``; None: the learned queries.
            trace: optional dict receiving intermediate tensors (parity tests).

        Returns:
            dict with per layer L stacked on dim 1: ``sem_cls_logits`` (B, L, Q_s, K_s),
            ``sem_mask_embed`` (B, L, Q_s, C), ``inst_cls_logits`` (B, L, Q, K_i), ``inst_mask_embed``
            (B, L, Q, C), ``box_code_raw`` (B, L, Q, 10) before refinement, ``box_code`` (B, L, Q, 10) the
            released code [x, y, log w, log l, z, log h, sin, cos, vx, vy] with x, y, z in metres;
            ``inst_ref_points`` (B, Q, 3) the last layer's refined references ([0, 1] of ``pc_range``),
            ``inst_queries`` (B, Q, C) the last layer's instance features.
        """
        bsz, ncam, _, h, w = img_feats.shape
        if volume.dim() != 5 or volume.shape[:2] != (bsz, self.embed_dims):
            raise ValueError(
                f'volume must be (B={bsz}, C={self.embed_dims}, X, Y, Z), got {tuple(volume.shape)}'
            )
        if inst_feats is None:
            feats, pos, ref = self.initial_instance_queries()
            inst_feats, inst_pos, inst_ref01 = (t[None].expand(bsz, -1, -1) for t in (feats, pos, ref))
        if inst_pos is None or inst_ref01 is None:
            raise ValueError('inst_feats, inst_pos and inst_ref01 go together')
        feats = self.input_proj(img_feats.flatten(0, 1)).view(bsz, ncam, self.embed_dims, h, w)
        padding = self.padding_mask((bsz, ncam, h, w), img_shape, img_padding, img_feats.device)
        img_pos = self.image_embedding(feats, img2lidar, img_shape, padding)
        keypoint_pos = None
        if self.with_keypoint_attn:
            if keypoint_feats is None or keypoint_coords01 is None:
                raise ValueError(
                    'the head cross-attends to keypoints: pass keypoint_feats / keypoint_coords01'
                )
            keypoint_pos = self.keypoint_pos_mlp(self.sine_pos(keypoint_coords01).to(keypoint_feats.dtype))
        if trace is not None:
            trace.update(input_proj=feats, image_pos=img_pos, keypoint_pos=keypoint_pos)

        def tokens(x: Tensor) -> Tensor:
            return x.permute(0, 1, 3, 4, 2).reshape(bsz, ncam * h * w, self.embed_dims)

        img_tokens, img_pos_tokens, key_mask = tokens(feats), tokens(img_pos), padding.reshape(bsz, -1)
        key_mask = key_mask if bool(key_mask.any()) else None
        inst_vref = self.voxel_reference(inst_ref01)
        sem = self.sem_content.weight[None].expand(bsz, -1, -1)
        sem_pos = self.sem_pos.weight[None].expand(bsz, -1, -1)
        sem_vref = self.voxel_reference(self.sem_ref.weight)[None].expand(bsz, -1, -1)
        inst = inst_feats
        sem_out, inst_out = [], []
        for i, (sem_layer, inst_layer) in enumerate(zip(self.sem_layers, self.inst_layers)):
            common = dict(
                img_tokens=img_tokens,
                img_pos=img_pos_tokens,
                volume=volume,
                gauss_feats=keypoint_feats,
                gauss_pos=keypoint_pos,
                img_key_padding_mask=key_mask,
            )
            sem_trace = {} if trace is not None and i == 0 else None
            inst_trace = {} if trace is not None and i == 0 else None
            sem = sem_layer(sem, sem_pos, sem_vref, inst, inst_pos, trace=sem_trace, **common)
            inst = inst_layer(inst, inst_pos, inst_vref, sem, sem_pos, trace=inst_trace, **common)
            if sem_trace is not None:
                trace.update({f'L0:semantic:{k}': v for k, v in sem_trace.items()})
                trace.update({f'L0:instance:{k}': v for k, v in inst_trace.items()})
            sem_out.append(sem)
            inst_out.append(inst)
        sem_q, inst_q = torch.stack(sem_out, 1), torch.stack(inst_out, 1)  # [B, L, Q, C]
        if trace is not None:
            trace.update(semantic_layers=sem_q, instance_layers=inst_q)

        raw = self.box_head(inst_q)
        refined, centre01 = self.box_coder.refine_centre(raw, inst_ref01[:, None])
        new_ref = centre01[:, -1]
        return dict(
            sem_cls_logits=self.sem_cls_head(sem_q),
            sem_mask_embed=self.sem_mask_head(sem_q),
            inst_cls_logits=self.inst_cls_head(inst_q),
            inst_mask_embed=self.inst_mask_head(inst_q),
            box_code_raw=raw,
            box_code=refined,
            inst_ref_points=new_ref,
            inst_queries=inst_q[:, -1],
        )

    @staticmethod
    def mask_logits(mask_embed: Tensor, volume: Tensor) -> Tensor:
        """(B, L, Q, C) . (B, C, X, Y, Z) -> (B, L, Q, X, Y, Z) mask logits."""
        return torch.einsum('blqc,bcxyz->blqxyz', mask_embed, volume)
