"""``LaGSAssociationTracker``: the single-frame LaGS with a baseline associator (Table I)."""

from __future__ import annotations

import contextlib
from collections.abc import Sequence

import torch
from mmdet3d.registry import MODELS
from mmdet3d.structures import Det3DDataSample
from torch import Tensor

from ...structures import NO_GT
from ..encoders.encoder_output import EncoderOutput
from ..utils import inject_shared
from ..utils.sample_meta import grid_pose, sequence_start
from .common import check_rank
from .lags import LaGS


@MODELS.register_module()
class LaGSAssociationTracker(LaGS):
    """A single-frame model whose track ids come from an association baseline (docs/baselines.md).

    Every frame is decoded without track queries and merged as a single frame; the ``tracker`` (an
    associator: ``LaGSPerFrameAssociator``, ``LaGSMinVISAssociator``, ``LaGSCTVISAssociator``,
    ``LaGSLCAAssociator``, ``LaGSAB3DMOTAssociator``) then gives each merged instance a track id from
    its voxels, class, pose and query embedding (``LaGSAssociator.track``). Inference runs frame by
    frame (batch 1, scenes in order).

    Training: without ``assoc_loss``, single frames as :class:`LaGS`. With ``assoc_head`` +
    ``assoc_loss`` (CTVIS), clips (``inputs['imgs']`` (B, T, N, 3, H, W)): every frame is decoded on
    its own with the single-frame losses; the association embeddings (``assoc_head`` on the decoded
    queries the decoder's matching assigned to a GT instance) of each frame are the anchors, those of
    the clip's other frames the keys (same GT id positive); the contrastive loss is ``loss_assoc``.
    Losses are averaged over samples and frames.

    Args:
        tracker: the associator's config (``grid`` from the model).
        assoc_head: association-embedding head on the decoded instance queries (CTVIS:
            ``CTVISEmbedHead``, ``embed_dims`` from the decoder); None: the associator compares the
            decoded queries themselves (MinVIS).
        assoc_loss: contrastive loss of ``assoc_head`` on clips (``CTVISContrastiveLoss``).
        frozen / **kwargs: as :class:`LaGS`. With every single-frame stage frozen, CTVIS training
            trains only the association head on the shared single-frame model (the Table-I setting).
    """

    def __init__(
        self,
        tracker: dict,
        assoc_head: dict | None = None,
        assoc_loss: dict | None = None,
        frozen: Sequence[str] = (),
        **kwargs,
    ) -> None:
        super().__init__(**kwargs)
        self.tracker = MODELS.build(inject_shared(tracker, grid=self.grid))
        # Built only when configured, so that every other config draws the same initial weights.
        self.assoc_head = None
        if assoc_head is not None:
            self.assoc_head = MODELS.build(inject_shared(assoc_head, embed_dims=self.decoder.embed_dims))
        self.assoc_loss = None if assoc_loss is None else MODELS.build(assoc_loss)
        if (self.assoc_head is None) != (self.assoc_loss is None):
            raise ValueError(
                'LaGSAssociationTracker: assoc_head and assoc_loss go together (CTVIS), set both or neither'
            )
        self.freeze(frozen)

    def loss(self, batch_inputs_dict: dict, batch_data_samples: list, **kwargs) -> dict[str, Tensor]:
        if self.assoc_loss is None:
            return super().loss(batch_inputs_dict, batch_data_samples)
        return self.contrastive_loss(
            check_rank(batch_inputs_dict['imgs'], 6, type(self).__name__), batch_data_samples
        )

    def contrastive_loss(self, imgs: Tensor, clips: list) -> dict[str, Tensor]:
        """CTVIS training on (B, T, N, 3, H, W) clips, ``clips`` B lists of T samples."""
        bsz, num_frames = imgs.shape[:2]
        totals: dict[str, Tensor] = {}
        frozen = self.single_frame_frozen

        def add(key: str, value: Tensor) -> None:
            totals[key] = totals.get(key, 0.0) + value / (bsz * num_frames)

        for b in range(bsz):
            embeds, gt_ids = [], []
            for t, sample in enumerate(clips[b]):
                # A frozen single-frame model only decodes and matches (its losses train nothing).
                with torch.no_grad() if frozen else contextlib.nullcontext():
                    out = self.forward_frame(imgs[b, t : t + 1], [sample])
                    losses, assigned_ids = self.frame_losses(out, [sample])
                if not frozen:
                    for key, value in losses.items():
                        add(key, value)
                ids = assigned_ids[0].to(imgs.device)
                matched = ids != NO_GT
                embeds.append(self.assoc_head(out.decoder['inst_queries'][0][matched]))
                gt_ids.append(ids[matched])
            for t in range(num_frames):
                keys = [u for u in range(num_frames) if u != t]
                key_embeds, key_ids = (
                    torch.cat([embeds[u] for u in keys]),
                    torch.cat([gt_ids[u] for u in keys]),
                )
                add('loss_assoc', self.assoc_loss(embeds[t], gt_ids[t], key_embeds, key_ids))
        return totals

    def predict_frame(self, imgs: Tensor, samples: list[Det3DDataSample]) -> tuple[list[dict], EncoderOutput]:
        """One frame: the single-frame merge, then the associator's ids (``tracks``: the fused
        instances given a track id, in the fusion's order, with class, score and box)."""
        if len(samples) != 1:
            raise ValueError(
                f'association runs one frame at a time, got a batch of {len(samples)}: set '
                'test_dataloader.batch_size=1 (LaGSSceneSequentialSampler keeps scenes in order)'
            )
        out = self.forward_frame(imgs, samples)
        fused = self.panoptic_fusion_head(out.decoder, out.encoder.voxel_feats)[0]
        queries = out.decoder['inst_queries'][0].detach()  # (Q, C)
        if self.assoc_head is not None:
            queries = self.assoc_head(queries)
        result = self.tracker.track(fused, grid_pose(samples[0]), sequence_start(samples[0]), queries)
        return [result], out.encoder
