"""``LaGS``: the single-frame detector that composes the stages of the paper from config."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from mmdet3d.models.detectors import Base3DDetector
from mmdet3d.registry import MODELS
from mmdet3d.structures import Det3DDataSample
from torch import Tensor

from ...structures import GridSpec
from ...structures.predictions import track_predictions
from ...structures.track_instances import LaGSTrackInstances
from ..encoders.encoder_output import EncoderOutput
from ..utils import inject_shared
from ..utils.sample_meta import stack_meta
from .common import (
    FrozenModulesMixin,
    LaGSFrameOutput,
    check_encoder_decoder,
    check_grid_frame,
    check_rank,
    write_predictions,
)


@MODELS.register_module()
class LaGS(FrozenModulesMixin, Base3DDetector):
    """Latent Gaussian Splatting for 4D panoptic occupancy, one frame at a time (training stage 1).

    Stages (paper sizes, B samples of N = 6 cameras): ``img_backbone`` + ``img_neck`` -> FPN levels
    (B, N, 256, h_l, w_l); ``view_transformer`` on level ``lss_level`` -> depth (B, N, 92, h, w) and the
    lifted volume (B, C, 200, 200, 16); ``voxel_backbone`` -> V0 / V1 / V2; ``encoder`` -> V and the
    Gaussians; ``decoder`` -> masks, classes, boxes; ``panoptic_fusion_head`` -> ``pred_pano_sem`` /
    ``pred_pano_inst`` (X, Y, Z). Losses: depth, Gaussian semantic CE, the panoptic criterion. Video
    models are subclasses (:class:`~.LaGSTracking`, :class:`~.LaGSAssociationTracker`) that change
    :meth:`loss` / :meth:`predict_frame`. Frames are the data's job (``LaGSGridFrame``).

    Args:
        grid: ``dict(range=[x0, y0, z0, x1, y1, z1] m, voxel_size=[3] m, frame='lidar' | 'ego')``,
            handed to every sub-module that takes it.
        img_backbone / img_neck / view_transformer / voxel_backbone / encoder / decoder: configs.
        panoptic_fusion_head: ``LaGSPanopticFusionHead`` config (classes come from the decoder).
        lss_level: index of the neck level that is lifted.
        frozen: top-level modules that training leaves as they are (:class:`FrozenModulesMixin`).
        box_range: [x0, y0, z0, x1, y1, z1] m of the released box code (release: +-51.2 m, z [-1, 5.4]),
            handed to the decoder and a refiner (None: their own configs give it).
        data_preprocessor: ``Det3DDataPreprocessor`` (frames) or ``LaGSClipDataPreprocessor``.
    """

    #: The stateful tracker of a video model (``reset`` / ``get_state`` / ``set_state``); None here.
    tracker: Any = None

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
        check_encoder_decoder(self.encoder, self.decoder)
        self.lss_level = lss_level
        c = self.decoder.classes
        self.panoptic_fusion_head = MODELS.build(
            inject_shared(
                panoptic_fusion_head,
                'LaGSPanopticFusionHead',
                thing_classes=c.thing,
                stuff_classes=c.stuff,
                free_label=c.free,
                semantic_classes=c.semantic,
            )
        )
        self.train_cfg, self.test_cfg = train_cfg, test_cfg
        # A subclass freezes again once its own modules are built (they may be named too).
        self.freeze(frozen)

    # ------------------------------------------------------------------ features
    def extract_img_feat(self, imgs: Tensor) -> list[Tensor]:
        """(B, N, 3, H, W) normalised images -> FPN levels, each (B, N, C, h_l, w_l)."""
        bsz, num_cams = imgs.shape[:2]
        feats = self.img_neck(self.img_backbone(imgs.flatten(0, 1)))
        feats = [feats] if isinstance(feats, Tensor) else feats
        if not 0 <= self.lss_level < len(feats):
            raise ValueError(f'lss_level={self.lss_level} but the neck gives {len(feats)} levels')
        return [f.view(bsz, num_cams, *f.shape[1:]) for f in feats]

    def extract_feat(self, batch_inputs_dict: dict) -> list[Tensor]:
        """Image features of ``batch_inputs_dict['imgs']`` (see :meth:`extract_img_feat`)."""
        return self.extract_img_feat(self.frames(batch_inputs_dict))

    def frames(self, batch_inputs_dict: dict) -> Tensor:
        """``inputs['imgs']``, checked to be single frames (B, N, 3, H, W)."""
        return check_rank(batch_inputs_dict['imgs'], 5, type(self).__name__)

    def forward_frame(
        self, imgs: Tensor, samples: Sequence[Det3DDataSample], tracks: LaGSTrackInstances | None = None
    ) -> LaGSFrameOutput:
        """Image, lifting, voxel, encoder and decoder stages on one frame (B, N, 3, H, W) of every
        sample; ``tracks`` (batch 1 only): propagated track queries placed before the detection queries."""
        if tracks is not None and imgs.shape[0] != 1:
            raise ValueError(f'track queries need a batch of 1 sample, got {imgs.shape[0]}')
        img_feats, depth, enc = self.encode_frame(imgs, samples)
        grid2img = stack_meta(samples, 'grid2img', imgs.device)
        img_shape = tuple(int(v) for v in imgs.shape[-2:])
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

    def encode_frame(
        self, imgs: Tensor, samples: Sequence[Det3DDataSample], **encoder_inputs
    ) -> tuple[list[Tensor], Tensor, EncoderOutput]:
        """Image, lifting, voxel and encoder stages of one frame (B, N, 3, H, W): (FPN levels, depth,
        encoder output); ``encoder_inputs`` go to the encoder (a streaming encoder's memory, SGE)."""
        check_grid_frame(samples, self.grid.frame)
        dev = imgs.device
        img_feats = self.extract_img_feat(imgs)
        grid2img, img_shape = stack_meta(samples, 'grid2img', dev), tuple(int(v) for v in imgs.shape[-2:])
        # The lifting's image -> grid matrix (float64 in the data, rounded to float32 once, as released);
        # a camera-aware depth net also reads the static calibrated camera -> grid.
        camera = dict(
            cam2img=stack_meta(samples, 'cam2img', dev),
            img_aug_matrix=stack_meta(samples, 'img_aug_mat', dev),
        )
        if getattr(self.view_transformer, 'needs_camera_params', False):
            camera['cam2grid'] = stack_meta(samples, 'cam2grid', dev)
        volume, depth = self.view_transformer(
            img_feats[self.lss_level], img2grid=stack_meta(samples, 'img2grid', dev), **camera
        )
        enc = self.encoder(self.voxel_backbone(volume), img_feats, grid2img, img_shape, **encoder_inputs)
        return img_feats, depth, enc

    def _forward(self, batch_inputs_dict: dict, batch_data_samples=None, **kwargs) -> dict:
        return self.forward_frame(self.frames(batch_inputs_dict), batch_data_samples).decoder

    # ------------------------------------------------------------------ training
    def frame_losses(
        self,
        out: LaGSFrameOutput,
        samples: Sequence[Det3DDataSample],
        track_gt_ids: list[Tensor] | None = None,
    ) -> tuple[dict[str, Tensor], list[Tensor]]:
        """Depth, Gaussian-semantic and panoptic losses of one decoded frame (every stage's
        ``loss(its outputs, samples)``), and per sample the GT instance id the decoder's last layer
        assigned to each instance query (``NO_GT``: none)."""
        losses = {}
        if getattr(self.view_transformer, 'loss_depth', None) is not None:
            losses.update(self.view_transformer.loss(out.depth, samples))
        losses.update(self.encoder.loss(out.encoder, samples))
        result = self.decoder.loss(out.decoder, samples, track_gt_ids)
        losses.update(result.losses)
        return losses, result.assigned_ids

    def loss(self, batch_inputs_dict: dict, batch_data_samples: list, **kwargs) -> dict[str, Tensor]:
        """Stage-1 losses of a batch of single frames."""
        imgs = self.frames(batch_inputs_dict)
        return self.frame_losses(self.forward_frame(imgs, batch_data_samples), batch_data_samples)[0]

    # ------------------------------------------------------------------ inference
    def predict(
        self,
        batch_inputs_dict: dict,
        batch_data_samples: list[Det3DDataSample],
        return_gaussians: bool | None = None,
        **kwargs,
    ) -> list[Det3DDataSample]:
        """Writes ``pred_pano_sem`` / ``pred_pano_inst`` ((X, Y, Z) int64, 0: none), ``pred_track_instances``
        (:meth:`predict_frame`) and, with ``return_gaussians`` (None: ``test_cfg``'s, default False),
        ``pred_gaussians`` / ``pred_occupancy`` into each data sample (``common.write_predictions``)."""
        results, enc = self.predict_frame(self.frames(batch_inputs_dict), batch_data_samples)
        if return_gaussians is None:
            return_gaussians = bool((self.test_cfg or {}).get('return_gaussians', False))
        return write_predictions(batch_data_samples, results, enc if return_gaussians else None)

    def predict_frame(self, imgs: Tensor, samples: list[Det3DDataSample]) -> tuple[list[dict], EncoderOutput]:
        """The fusion head's result per sample with ``tracks``, and the frame's encoder output.

        A single-frame model's tracks are the fused instances, ids = query index + 1 (fresh every frame).
        """
        out = self.forward_frame(imgs, samples)
        results = self.panoptic_fusion_head(out.decoder, out.encoder.voxel_feats)
        for r in results:
            r['tracks'] = track_predictions(
                r['inst_query_idx'] + 1, r['inst_scores'], r['inst_labels'], r['inst_boxes']
            )
        return results, out.encoder
