"""``LaGS``: the detector that composes every stage of the paper from config."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from mmdet3d.models.detectors import Base3DDetector
from mmdet3d.registry import MODELS
from mmdet3d.structures import Det3DDataSample
from torch import Tensor

from ...structures import NO_GT, GridSpec
from ...structures.predictions import gaussian_predictions, track_predictions
from ...structures.track_instances import LaGSTrackInstances
from ..encoders.encoder_output import EncoderOutput
from ..losses.depth_loss import pad_depth_like_images
from ..trackers.associators import LaGSAssociator, instances_from_panoptic, relabel
from ..trackers.runtime_tracker import LaGSTrackFrame, instances_from_decoded
from ..utils import inject_shared
from ..utils.sample_meta import grid_pose, meta, sequence_start, stack_meta, timestamp

#: The modules of the single-frame model (what ``frozen`` must list to train only tracking parts).
SINGLE_FRAME_MODULES = (
    'img_backbone',
    'img_neck',
    'view_transformer',
    'voxel_backbone',
    'encoder',
    'decoder',
)


@dataclass
class LaGSFrameOutput:
    """Everything one frame's forward produced (``LaGS.iter_clip`` yields it with the losses).

    Attributes:
        img_feats: FPN levels, each (B, N, C, h_l, w_l).
        depth: (B, N, D, h, w) depth distribution of the lifted level.
        encoder: the encoder's result (V, Gaussians).
        decoder: the decoder's forward result (per-layer predictions, queries, reference points).
        frame: clip training only: the decoded queries as track instances (detached, with their GT ids).
        refined: clip training only: ``frame`` after the refiner.
    """

    img_feats: list[Tensor]
    depth: Tensor
    encoder: EncoderOutput
    decoder: dict
    frame: LaGSTrackInstances | None = None
    refined: LaGSTrackInstances | None = None


@MODELS.register_module()
class LaGS(Base3DDetector):
    """Latent Gaussian Splatting for 4D panoptic occupancy tracking, composed from config.

    Single frame (training stage 1), shapes at the paper configuration, B samples of N = 6 cameras:

    1. ``img_backbone`` + ``img_neck`` on the (B * N) images -> FPN levels (B, N, 256, h_l, w_l);
    2. ``view_transformer`` (``LSSViewTransformer``) on level ``lss_level`` (stride 16): depth
       (B, N, 92, h, w) and the lifted volume (B, C, 200, 200, 16);
    3. ``voxel_backbone`` (``VoxelFPN``): V0 / V1 / V2;
    4. ``encoder`` (``LatentGaussianEncoder`` or ``COTREncoder``): the final volume V
       (B, 256, 200, 200, 16) and the coarse Gaussians;
    5. ``decoder`` (``TrackOccDecoder``): instance + semantic queries -> masks, classes, boxes;
    6. ``panoptic_fusion_head`` (``LaGSPanopticFusionHead``): the per-voxel merge into
       ``pred_pano_sem`` / ``pred_pano_inst`` (X, Y, Z), which ``Occ4DPanopticMetric`` reads.

    Losses: depth (view transformer), Gaussian semantic CE (encoder), the panoptic criterion
    (decoder), the refiner loss (``refiner_loss``, clip training).

    Tracking (training stage 2), enabled by ``tracker``:

    - inference runs frame by frame (batch 1, scenes in order: ``LaGSSceneSequentialSampler``); the
      runtime tracker is reset by the data (``sequence_start``), propagates the previous frame's
      tracks (predicted motion, ego compensation) as extra queries of the decoder, the ``refiner``
      (``PFTrackRefiner``) refines every decoded query, the tracker records, births, ages and
      reports (``LaGSRuntimeTracker.update``, the release's bookkeeping, slots in its order: detection
      queries first), and the fusion head merges the reported slots with their ids;
    - clip training (``inputs['imgs']`` (B, T, N, 3, H, W), from ``LaGSClipDataPreprocessor``): frame
      0 is Hungarian-matched; matched queries become tracks that keep their GT for the rest of the
      clip (a track whose GT vanished is a negative); decoded queries are detached before the
      refiner, so memory does not grow with T, while a later frame's loss still reaches the refiner
      through the propagated track queries.

    The model never converts frames: ``LaGSGridFrame`` in the pipeline writes the grid-frame camera
    matrices (``grid2img``, ``grid2cam``), pose (``grid2global``) and GT boxes, and the model checks
    that the data's ``grid_frame`` is ``grid.frame``.

    Args:
        grid: the voxel grid, ``dict(range=[x_min, y_min, z_min, x_max, y_max, z_max] m,
            voxel_size=[3] m, frame='lidar' | 'ego')``; handed to every sub-module that takes it.
        box_range: [x0, y0, z0, x1, y1, z1] metres, the box range of the released box code
            (:class:`~lags.models.task_modules.ReleasedBoxCoder`; the release: +-51.2 m, z [-1, 5.4]),
            handed to the decoder (its released head) and the refiner as their ``pc_range``; None:
            they take theirs from their own configs (a model without the released heads needs none).
        img_backbone / img_neck / view_transformer / voxel_backbone / encoder / decoder: configs.
        panoptic_fusion_head: ``LaGSPanopticFusionHead`` config (classes come from the decoder).
        lss_level: index of the neck level (stride ``view_transformer.downsample``) that is lifted.
        tracker: ``LaGSRuntimeTracker`` config (None: single-frame model, fresh ids every frame).
        refiner: ``PFTrackRefiner`` config (None or ``enabled=False``: no refinement); ``embed_dims``
            and ``num_classes`` (thing classes) come from the decoder.
        refiner_loss: ``PFTrackRefinerLoss`` config (stage-2 training).
        assoc_head: association-embedding head on the decoded instance queries (CTVIS:
            ``CTVISEmbedHead``; ``embed_dims`` comes from the decoder); None: the associators compare
            the decoded queries themselves (MinVIS).
        assoc_loss: contrastive loss of ``assoc_head`` on clips (``CTVISContrastiveLoss``); set, clip
            training trains the single-frame model and the head (no track queries).
        frozen: names of top-level modules (e.g. ``'encoder'``) that training leaves as they are: their
            parameters get no gradient and they stay in eval mode (BatchNorm statistics and dropout
            fixed). With every single-frame stage frozen, CTVIS clip training trains only the
            association head on a shared single-frame model (the Table-I setting).
        data_preprocessor: ``Det3DDataPreprocessor`` (frames) or ``LaGSClipDataPreprocessor`` (clips).
    """

    def __init__(
        self,
        grid: GridSpec | Mapping,
        img_backbone: dict,
        img_neck: dict,
        view_transformer: dict,
        voxel_backbone: dict,
        encoder: dict,
        decoder: dict,
        panoptic_fusion_head: dict | None = None,
        lss_level: int = 0,
        tracker: dict | None = None,
        refiner: dict | None = None,
        refiner_loss: dict | None = None,
        assoc_head: dict | None = None,
        assoc_loss: dict | None = None,
        frozen: Sequence[str] = (),
        box_range: Sequence[float] | None = None,
        data_preprocessor: dict | None = None,
        train_cfg: dict | None = None,
        test_cfg: dict | None = None,
        init_cfg: dict | list | None = None,
    ) -> None:
        super().__init__(data_preprocessor=data_preprocessor, init_cfg=init_cfg)
        self.grid = GridSpec.coerce(grid)
        self.img_backbone = MODELS.build(img_backbone)
        self.img_neck = MODELS.build(img_neck)
        self.view_transformer = MODELS.build(inject_shared(view_transformer, grid=self.grid))
        self.voxel_backbone = MODELS.build(voxel_backbone)
        self.encoder = MODELS.build(inject_shared(encoder, grid=self.grid))
        # The released box code's range, like the grid, is one value the stages that use it share.
        self.box_range = None if box_range is None else tuple(float(v) for v in box_range)
        boxes = {} if self.box_range is None else dict(box_range=self.box_range)
        self.decoder = MODELS.build(inject_shared(decoder, grid=self.grid, **boxes))
        self._check_encoder_decoder()
        self.lss_level = lss_level
        classes = self.decoder.classes
        self.panoptic_fusion_head = MODELS.build(
            inject_shared(
                panoptic_fusion_head,
                'LaGSPanopticFusionHead',
                thing_classes=classes.thing,
                stuff_classes=classes.stuff,
                free_label=classes.free,
                semantic_classes=classes.semantic,
            )
        )
        # The runtime tracker is explicit per-sequence state (not an nn.Module: nothing to learn or
        # save); the data resets it at every sequence start.
        self.runtime_tracker = (
            None if tracker is None else MODELS.build(inject_shared(tracker, grid=self.grid))
        )
        self.refiner = None
        if refiner is not None:
            self.refiner = MODELS.build(
                inject_shared(
                    refiner,
                    grid=self.grid,
                    embed_dims=self.decoder.embed_dims,
                    num_classes=classes.num_thing,
                    **({} if self.box_range is None else dict(pc_range=self.box_range)),
                )
            )
        self.refiner_loss = None
        if refiner_loss is not None:
            self.refiner_loss = MODELS.build(inject_shared(refiner_loss, thing_classes=classes.thing))
        # Built only when configured, so that every other config draws the same initial weights.
        self.assoc_head = None
        if assoc_head is not None:
            self.assoc_head = MODELS.build(inject_shared(assoc_head, embed_dims=self.decoder.embed_dims))
        self.assoc_loss = None if assoc_loss is None else MODELS.build(assoc_loss)
        if (self.assoc_head is None) != (self.assoc_loss is None):
            raise ValueError('LaGS: assoc_head and assoc_loss go together (CTVIS), set both or neither')
        self.train_cfg = train_cfg
        self.test_cfg = test_cfg
        self.frozen = tuple(frozen)
        for name in self.frozen:
            module = getattr(self, name, None)
            if not isinstance(module, torch.nn.Module):
                raise ValueError(
                    f'LaGS: frozen names {name!r}, which is not a module of this model (its modules: '
                    f'{[n for n, _ in self.named_children()]})'
                )
            module.requires_grad_(False)

    def train(self, mode: bool = True) -> LaGS:
        """As ``nn.Module.train``, but the ``frozen`` modules stay in eval mode."""
        super().train(mode)
        for name in self.frozen:
            getattr(self, name).eval()
        return self

    @property
    def single_frame_frozen(self) -> bool:
        """Whether every stage of the single-frame model is frozen (only the tracking parts train)."""
        return set(SINGLE_FRAME_MODULES) <= set(self.frozen)

    def _check_encoder_decoder(self) -> None:
        """The decoder cross-attends to coarse Gaussians iff the encoder provides them."""
        provides = bool(getattr(self.encoder, 'provides_coarse_gaussians', False))
        wants = bool(self.decoder.with_gaussian_attn)
        if provides != wants:
            enc = type(self.encoder).__name__
            fix = (
                'set model.decoder.with_gaussian_attn=False'
                if not provides
                else 'give the encoder a coarse stream the decoder can attend to, or set '
                'model.decoder.with_gaussian_attn=True'
            )
            raise ValueError(
                f'LaGS: the decoder has with_gaussian_attn={wants} but the encoder {enc} '
                f'{"provides" if provides else "provides no"} coarse Gaussians (single stream or dense '
                f'encoder); {fix}'
            )

    # ------------------------------------------------------------------ features
    def extract_img_feat(self, imgs: Tensor) -> list[Tensor]:
        """(B, N, 3, H, W) normalised images -> FPN levels, each (B, N, C, h_l, w_l)."""
        if imgs.dim() != 5:
            raise ValueError(f'LaGS expects multi-view images (B, N, 3, H, W), got {tuple(imgs.shape)}')
        bsz, num_cams = imgs.shape[:2]
        feats = self.img_backbone(imgs.flatten(0, 1))
        feats = self.img_neck(feats)
        if isinstance(feats, Tensor):
            feats = [feats]
        if not 0 <= self.lss_level < len(feats):
            raise ValueError(f'lss_level={self.lss_level} but the neck gives {len(feats)} levels')
        return [f.view(bsz, num_cams, *f.shape[1:]) for f in feats]

    def extract_feat(self, batch_inputs_dict: dict) -> list[Tensor]:
        """Image features of ``batch_inputs_dict['imgs']`` (see :meth:`extract_img_feat`)."""
        return self.extract_img_feat(batch_inputs_dict['imgs'])

    def _check_frame(self, samples: Sequence[Det3DDataSample]) -> None:
        for i, sample in enumerate(samples):
            frame = meta(sample, 'grid_frame', i)
            if frame != self.grid.frame:
                raise ValueError(
                    f'data sample {i} is in grid frame {frame!r} (LaGSGridFrame in the pipeline) but '
                    f"model.grid.frame is {self.grid.frame!r}: set both to the frame of the dataset's labels"
                )

    def _forward_frame(
        self, imgs: Tensor, samples: Sequence[Det3DDataSample], tracks: LaGSTrackInstances | None = None
    ) -> LaGSFrameOutput:
        """Runs the image, lifting, voxel, encoder and decoder stages on one frame of every sample.

        ``tracks`` (batch 1 only): propagated track queries placed before the detection queries.
        """
        if tracks is not None and imgs.shape[0] != 1:
            raise ValueError(f'track queries need a batch of 1 sample, got {imgs.shape[0]}')
        self._check_frame(samples)
        device = imgs.device
        img_feats = self.extract_img_feat(imgs)
        grid2img = stack_meta(samples, 'grid2img', device)
        img_shape = tuple(int(v) for v in imgs.shape[-2:])
        # The lifting's image -> grid matrix (float64 in the data, rounded to float32 once, as released);
        # the camera vector of a camera-aware depth net reads the static calibrated camera -> grid.
        camera = dict(cam2img=stack_meta(samples, 'cam2img', device))
        camera['img_aug_matrix'] = stack_meta(samples, 'img_aug_mat', device)
        if getattr(self.view_transformer, 'needs_camera_params', False):
            camera['cam2grid'] = stack_meta(samples, 'cam2grid', device)
        volume, depth = self.view_transformer(
            img_feats[self.lss_level], img2grid=stack_meta(samples, 'img2grid', device), **camera
        )
        pyramid = self.voxel_backbone(volume)
        enc = self.encoder(pyramid, img_feats, grid2img, img_shape)
        dec = self.decoder(
            enc.voxel_feats,
            img_feats,
            grid2img,
            img_shape,
            gauss_feats=enc.coarse_feats,
            gauss_means=enc.coarse_means,
            track_queries=None if tracks is None else tracks.query[None],
            track_ref_points=None if tracks is None else tracks.ref_points[None],
        )
        return LaGSFrameOutput(img_feats=img_feats, depth=depth, encoder=enc, decoder=dec)

    def _forward(self, batch_inputs_dict: dict, batch_data_samples=None, **kwargs):
        return self._forward_frame(batch_inputs_dict['imgs'], batch_data_samples).decoder

    # ------------------------------------------------------------------ training
    def _frame_losses(
        self,
        out: LaGSFrameOutput,
        imgs: Tensor,
        samples: Sequence[Det3DDataSample],
        track_gt_ids: list[Tensor] | None = None,
    ) -> tuple[dict[str, Tensor], list[Tensor]]:
        """Depth, Gaussian-semantic and panoptic losses of one decoded frame, and per sample the GT
        instance id the decoder's last layer assigned to each instance query."""
        device = imgs.device
        losses: dict[str, Tensor] = {}
        if getattr(self.view_transformer, 'loss_depth', None) is not None:
            if not all('gt_depth' in s for s in samples):
                raise KeyError('the depth loss needs gt_depth in every data sample (LaGSPointsToDepth)')
            gt_depth = torch.stack([s.gt_depth for s in samples]).to(device)
            losses.update(self.view_transformer.loss(out.depth, pad_depth_like_images(gt_depth, imgs)))
        for i, sample in enumerate(samples):
            if 'gt_pano_sem' not in sample or 'mask_camera' not in sample:
                raise KeyError(
                    f'data sample {i} has no gt_pano_sem / mask_camera; load them with LaGSLoadOccPanopticGT'
                )
        sem = torch.stack([s.gt_pano_sem for s in samples]).to(device).long()
        visible = torch.stack([s.mask_camera for s in samples]).to(device).bool()
        losses.update(self.encoder.loss(out.encoder, sem, visible))
        result = self.decoder.loss(out.decoder, out.encoder.voxel_feats, samples, track_gt_ids)
        losses.update(result.losses)
        return losses, result.assigned_ids

    def loss(self, batch_inputs_dict: dict, batch_data_samples: list, **kwargs) -> dict:
        imgs = batch_inputs_dict['imgs']
        if imgs.dim() == 6:
            if self.assoc_loss is not None:
                return self._loss_clips_contrastive(imgs, batch_data_samples)
            return self._loss_clips(imgs, batch_data_samples)
        out = self._forward_frame(imgs, batch_data_samples)
        return self._frame_losses(out, imgs, batch_data_samples)[0]

    # ------------------------------------------------------------------ tracking
    @property
    def _buffer_sizes(self) -> dict[str, int]:
        """History / future sizes of the track state: the refiner's, else the track defaults."""
        if self.refiner is None:
            return {}
        return dict(num_history=self.refiner.num_history, num_future=self.refiner.num_future)

    def _refine(self, frame: LaGSTrackInstances) -> LaGSTrackInstances:
        if self.refiner is None:
            return frame
        if getattr(self.refiner, 'variant', None) == 'released':
            # The released ST-Refiner attends across tracks with the decoder's query positions.
            return self.refiner(frame, self.decoder.query_pos(frame.ref_points))
        return self.refiner(frame)

    def _mover(self):
        if self.runtime_tracker is None:
            raise RuntimeError('clip training propagates tracks with the runtime tracker: set model.tracker')
        return self.runtime_tracker

    def _loss_clips(self, imgs: Tensor, clips: list) -> dict:
        """Stage-2 training on (B, T, ...) clips; losses are averaged over samples and frames."""
        if not isinstance(clips[0], (list, tuple)):
            raise ValueError('clip inputs (B, T, N, 3, H, W) need data_samples as B lists of T samples')
        bsz, num_frames = imgs.shape[:2]
        totals: dict[str, Tensor] = {}
        for b in range(bsz):
            for _, losses in self.iter_clip(imgs[b], clips[b]):
                for key, value in losses.items():
                    totals[key] = totals.get(key, 0.0) + value / (bsz * num_frames)
        return totals

    def iter_clip(
        self, imgs: Tensor, clip: Sequence[Det3DDataSample]
    ) -> Iterator[tuple[LaGSFrameOutput, dict[str, Tensor]]]:
        """Clip training of one sample, frame by frame: yields (frame outputs, frame losses).

        Args:
            imgs: (T, N, 3, H, W) preprocessed images of the clip.
            clip: its T data samples, in time order.
        """
        tracks: LaGSTrackInstances | None = None
        prev_pose = prev_time = None
        for t, sample in enumerate(clip):
            pose, time = grid_pose(sample), timestamp(sample)
            if tracks is not None:
                tracks = self._mover().move(tracks, prev_pose, pose, time - prev_time)
            out = self._forward_frame(imgs[t : t + 1], [sample], tracks)
            fixed = None if tracks is None else [tracks.gt_ids]
            losses, assigned_ids = self._frame_losses(out, imgs[t : t + 1], [sample], track_gt_ids=fixed)
            # Detached after decoding, before refinement: an earlier frame's decoder gets no
            # gradient from later frames, the refiner does (through the track queries).
            frame = instances_from_decoded(out.decoder, tracks, **self._buffer_sizes).detach()
            frame = frame.replace(gt_ids=assigned_ids[0].to(frame.device))
            refined = self._refine(frame)
            if self.refiner_loss is not None and refined is not frame:
                losses.update(self.refiner_loss(refined, clip, t))
            out.frame, out.refined = frame, refined
            yield out, losses
            # Tracks persist for the clip (a track whose GT vanished stays, as a negative);
            # detections matched to a GT are born.
            is_track = torch.arange(len(frame), device=frame.device) < out.decoder['num_track_queries']
            keep = is_track | (frame.gt_ids != NO_GT)
            tracks = refined[keep] if bool(keep.any()) else None
            prev_pose, prev_time = pose, time

    # ------------------------------------------------------------------ inference
    def predict(
        self,
        batch_inputs_dict: dict,
        batch_data_samples: list[Det3DDataSample],
        return_gaussians: bool | None = None,
        **kwargs,
    ) -> list[Det3DDataSample]:
        """Predicts each sample's panoptic volumes and tracks (and, on request, its Gaussians).

        Writes into each data sample:

        - ``pred_pano_sem`` / ``pred_pano_inst``: (X, Y, Z) int64 class / instance id (0: none);
        - ``pred_track_instances`` (``lags.structures.predictions.track_predictions``): ``ids`` (K,),
          ``scores`` (K,), ``labels`` (K,) dataset classes, ``boxes`` (K, 9) grid frame: the runtime
          tracker's reported tracks; an association baseline's fused instances it gave an id; for a
          single-frame model the fused instances, ids = query index + 1;
        - with ``return_gaussians`` (None: ``test_cfg['return_gaussians']``, default False) and an
          encoder that has Gaussians: ``pred_gaussians`` (one row per Gaussian,
          ``gaussian_predictions``) and ``pred_occupancy`` (X, Y, Z) splatted occupancy, eq. (1).
        """

        imgs = batch_inputs_dict['imgs']
        if self.runtime_tracker is None:
            out = self._forward_frame(imgs, batch_data_samples)
            results = self.panoptic_fusion_head(out.decoder, out.encoder.voxel_feats)
            for result in results:
                result['tracks'] = track_predictions(
                    result['inst_query_idx'] + 1,
                    result['inst_scores'],
                    result['inst_labels'],
                    result['inst_boxes'],
                )
                result['encoder'] = out.encoder
        elif isinstance(self.runtime_tracker, LaGSAssociator):
            results = [self._predict_associated(imgs, batch_data_samples)]
        else:
            results = [self._predict_tracking(imgs, batch_data_samples)]
        if return_gaussians is None:
            return_gaussians = bool((self.test_cfg or {}).get('return_gaussians', False))
        for b, (sample, result) in enumerate(zip(batch_data_samples, results)):
            sample.set_field(result['pano_sem'].cpu(), 'pred_pano_sem')
            sample.set_field(result['pano_inst'].cpu(), 'pred_pano_inst')
            sample.set_field(result['tracks'], 'pred_track_instances')
            enc = result['encoder']
            if return_gaussians and enc.gaussians is not None:
                sample.set_field(gaussian_predictions(enc.gaussians, b), 'pred_gaussians')
                if enc.occupancy is not None:
                    sample.set_field(enc.occupancy[b].detach().cpu(), 'pred_occupancy')
        return batch_data_samples

    def _predict_tracking(self, imgs: Tensor, samples: list[Det3DDataSample]) -> dict:
        """One frame of sequential tracking inference; ids come from the runtime tracker.

        Returns the fusion head's result with ``tracks`` (the reported tracks, ``track_predictions``)
        and ``encoder`` (the frame's ``EncoderOutput``).
        """

        if len(samples) != 1:
            raise ValueError(
                f'tracking inference runs one frame at a time, got a batch of {len(samples)}: set '
                'test_dataloader.batch_size=1 (LaGSSceneSequentialSampler keeps scenes in order)'
            )
        sample = samples[0]
        tracker = self.runtime_tracker
        tracks = tracker.propagate(
            grid_pose(sample),
            timestamp(sample),
            sequence_start=sequence_start(sample),
        )
        out = self._forward_frame(imgs, samples, tracks)
        decoded = instances_from_decoded(out.decoder, tracks, **self._buffer_sizes)
        # The decoder puts the track queries first; the release's slots are the detection queries
        # first, then the tracks (slot -> decoder row).
        num, num_tracks = len(decoded), out.decoder['num_track_queries']
        rows = torch.cat([torch.arange(num_tracks, num), torch.arange(num_tracks)]).to(decoded.device)
        head = decoded[rows]
        refined = self._refine(head)
        reported = tracker.update(
            LaGSTrackFrame(
                slots=tracker.slots(head[: num - num_tracks], tracks),
                head=head,
                refined=None if refined is head else refined,
            )
        )
        inst = reported.instances
        probs, ids = self.panoptic_fusion_head.tracked_scores(
            num, decoded.num_classes, rows[reported.frame_index], inst.ids, inst.cls_logits
        )
        result = self.panoptic_fusion_head(
            out.decoder, out.encoder.voxel_feats, inst_ids=[ids], inst_probs=[probs]
        )[0]
        labels = (
            self.panoptic_fusion_head.classes.thing_label(inst.cls_logits.argmax(-1))
            if len(inst)
            else inst.ids.new_zeros(0)
        )
        result['tracks'] = track_predictions(inst.ids, inst.scores, labels, inst.boxes)
        result['encoder'] = out.encoder
        return result

    def _predict_associated(self, imgs: Tensor, samples: list[Det3DDataSample]) -> dict:
        """One frame of a single-frame model whose ids come from an association baseline.

        The frame is decoded without track queries and merged as a single frame (ids = query
        index + 1); the associator (``model.tracker``, e.g. ``LaGSMinVISAssociator``) then maps each
        merged instance to a track id from its voxels, class, pose and decoded query embedding
        (``inst_queries`` (1, Q, C)). Returns the fusion head's result with ``pano_inst`` relabelled,
        ``tracks`` (the fused instances given a track id, in the fusion's order, with its class,
        score and box) and ``encoder`` (the frame's ``EncoderOutput``).
        """

        if len(samples) != 1:
            raise ValueError(
                f'association runs one frame at a time, got a batch of {len(samples)}: set '
                'test_dataloader.batch_size=1 (LaGSSceneSequentialSampler keeps scenes in order)'
            )
        sample = samples[0]
        out = self._forward_frame(imgs, samples)
        result = self.panoptic_fusion_head(out.decoder, out.encoder.voxel_feats)[0]
        queries = out.decoder['inst_queries'][0].detach()  # (Q, C)
        if self.assoc_head is not None:
            queries = self.assoc_head(queries)
        queries = queries.float().cpu().numpy()
        pano_inst = result['pano_inst'].cpu().numpy()
        present = np.unique(pano_inst[pano_inst > 0])
        frame, values = instances_from_panoptic(
            result['pano_sem'].cpu().numpy(),
            pano_inst,
            grid_pose(sample).numpy(),
            sequence_start(sample),
            embeddings={int(v): queries[int(v) - 1] for v in present},
        )
        ids = self.runtime_tracker.associate(frame)
        relabelled = relabel(pano_inst, values, ids)
        result['pano_inst'] = torch.as_tensor(relabelled, device=result['pano_inst'].device)
        # A fused instance (id query + 1 before the relabelling) is a track where it got an id > 0.
        track_of = dict(zip(values.tolist(), ids.tolist()))
        query = result['inst_query_idx']
        track_ids = torch.as_tensor([track_of.get(q + 1, 0) for q in query.tolist()], dtype=torch.long)
        keep = (track_ids > 0).nonzero().squeeze(1)
        rows = keep.to(query.device)
        result['tracks'] = track_predictions(
            track_ids[keep],
            result['inst_scores'][rows],
            result['inst_labels'][rows],
            result['inst_boxes'][rows],
        )
        result['encoder'] = out.encoder
        return result

    def _loss_clips_contrastive(self, imgs: Tensor, clips: list) -> dict:
        """CTVIS training on (B, T, ...) clips: every frame is decoded on its own (no track queries)
        with the single-frame losses; the association embeddings (``assoc_head`` on the decoded
        queries the decoder's matching assigned to a GT instance) of each frame are the anchors, those
        of the clip's other frames the keys (same GT id positive). Losses are averaged over samples
        and frames; the contrastive one is ``loss_assoc``."""
        if not isinstance(clips[0], (list, tuple)):
            raise ValueError('clip inputs (B, T, N, 3, H, W) need data_samples as B lists of T samples')
        bsz, num_frames = imgs.shape[:2]
        totals: dict[str, Tensor] = {}
        frozen = self.single_frame_frozen
        for b in range(bsz):
            embeds, gt_ids = [], []
            for t, sample in enumerate(clips[b]):
                # A frozen single-frame model only decodes and matches (its losses train nothing).
                with torch.no_grad() if frozen else contextlib.nullcontext():
                    out = self._forward_frame(imgs[b, t : t + 1], [sample])
                    losses, assigned_ids = self._frame_losses(out, imgs[b, t : t + 1], [sample])
                if not frozen:
                    for key, value in losses.items():
                        totals[key] = totals.get(key, 0.0) + value / (bsz * num_frames)
                ids = assigned_ids[0].to(imgs.device)
                matched = ids != NO_GT
                embeds.append(self.assoc_head(out.decoder['inst_queries'][0][matched]))
                gt_ids.append(ids[matched])
            for t in range(num_frames):
                others = [u for u in range(num_frames) if u != t]
                loss = self.assoc_loss(
                    embeds[t],
                    gt_ids[t],
                    torch.cat([embeds[u] for u in others]),
                    torch.cat([gt_ids[u] for u in others]),
                )
                totals['loss_assoc'] = totals.get('loss_assoc', 0.0) + loss / (bsz * num_frames)
        return totals
