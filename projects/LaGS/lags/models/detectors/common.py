"""What the LaGS detectors share besides the stages: the frame output, freezing, build checks."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from ...structures.predictions import gaussian_predictions
from ...structures.track_instances import LaGSTrackInstances
from ..encoders.encoder_output import EncoderOutput
from ..utils.sample_meta import meta

#: The modules of the single-frame model (what ``frozen`` must list to train only the tracking parts).
SINGLE_FRAME_MODULES = (
    'img_backbone',
    'img_neck',
    'view_transformer',
    'voxel_backbone',
    'encoder',
    'decoder',
)


class FrozenModulesMixin:
    """Freezes named child modules of an ``nn.Module``: no gradient, always in eval mode (BatchNorm
    statistics and dropout fixed), whatever ``train()`` is called with."""

    frozen: tuple[str, ...] = ()

    def freeze(self, names: Sequence[str]) -> None:
        """Freezes the children ``names`` (call after they are built); an unknown name is named."""
        self.frozen = tuple(names)
        for name in self.frozen:
            module = getattr(self, name, None)
            if not isinstance(module, torch.nn.Module):
                raise ValueError(
                    f'{type(self).__name__}: frozen names {name!r}, which is not a module of this model '
                    f'(its modules: {[n for n, _ in self.named_children()]})'
                )
            module.requires_grad_(False)

    def train(self, mode: bool = True):
        """As ``nn.Module.train``, but the ``frozen`` modules stay in eval mode."""
        super().train(mode)
        for name in self.frozen:
            getattr(self, name).eval()
        return self

    @property
    def single_frame_frozen(self) -> bool:
        """Whether every stage of the single-frame model is frozen (only the tracking parts train)."""
        return set(SINGLE_FRAME_MODULES) <= set(self.frozen)


@dataclass
class LaGSFrameOutput:
    """Everything one frame's forward produced (``LaGS.forward_frame``).

    Attributes:
        img_feats: FPN levels, each (B, N, C, h_l, w_l); depth: (B, N, D, h, w) of the lifted level.
        encoder: the encoder's result (V, Gaussians); decoder: the decoder's forward result.
        frame / refined: clip training of ``LaGSTracking`` only: the decoded queries as track
            instances (detached, with their GT ids), and after the refiner.
    """

    img_feats: list[Tensor]
    depth: Tensor
    encoder: EncoderOutput
    decoder: dict
    frame: LaGSTrackInstances | None = None
    refined: LaGSTrackInstances | None = None


def check_encoder_decoder(encoder: torch.nn.Module, decoder: torch.nn.Module) -> None:
    """The decoder cross-attends to coarse Gaussians iff the encoder provides them."""
    provides = bool(getattr(encoder, 'provides_coarse_gaussians', False))
    wants = bool(decoder.with_gaussian_attn)
    if provides != wants:
        fix = (
            'set model.decoder.with_gaussian_attn=False'
            if not provides
            else 'give the encoder a coarse stream the decoder can attend to, or set '
            'model.decoder.with_gaussian_attn=True'
        )
        raise ValueError(
            f'LaGS: the decoder has with_gaussian_attn={wants} but the encoder {type(encoder).__name__} '
            f'{"provides" if provides else "provides no"} coarse Gaussians (single stream or dense '
            f'encoder); {fix}'
        )


def check_rank(imgs: Tensor, dims: int, model: str) -> Tensor:
    """``imgs`` if it has ``dims`` dimensions (5: frames (B, N, 3, H, W), 6: clips (B, T, N, 3, H, W)),
    else an error naming the model type and the data preprocessor that fit the input."""
    if imgs.dim() == dims:
        return imgs
    got = {5: 'single frames (B, N, 3, H, W)', 6: 'clips (B, T, N, 3, H, W)'}.get(imgs.dim(), 'images')
    fix = (
        "a single-frame model (model.type='LaGS', or LaGSAssociationTracker without assoc_loss)"
        if imgs.dim() == 5
        else "model.type='LaGSTracking' (track queries) or LaGSAssociationTracker with assoc_loss (CTVIS)"
    )
    want = 'single frames (B, N, 3, H, W)' if dims == 5 else 'clips (B, T, N, 3, H, W)'
    raise ValueError(
        f'{model} takes {want}, got {got} of shape {tuple(imgs.shape)}: {got} train {fix}; clips come from '
        "model.data_preprocessor=dict(type='LaGSClipDataPreprocessor') and a dataset with num_frames=T"
    )


def check_grid_frame(samples: Sequence, frame: str) -> None:
    """Every data sample is in the model's grid frame (``grid_frame``, written by ``LaGSGridFrame``)."""
    for i, sample in enumerate(samples):
        if meta(sample, 'grid_frame', i) != frame:
            raise ValueError(
                f'data sample {i} is in grid frame {meta(sample, "grid_frame", i)!r} (LaGSGridFrame in the '
                f"pipeline) but model.grid.frame is {frame!r}: set both to the frame of the dataset's labels"
            )


def write_predictions(samples: list, results: list[dict], gaussians_of: EncoderOutput | None) -> list:
    """Writes each sample's ``pred_pano_sem`` / ``pred_pano_inst`` / ``pred_track_instances`` from its
    result (``pano_sem``, ``pano_inst``, ``tracks``) and, with ``gaussians_of`` (the frame's encoder
    output, given on request) and Gaussians there, ``pred_gaussians`` and ``pred_occupancy``."""
    for b, (sample, result) in enumerate(zip(samples, results)):
        sample.set_field(result['pano_sem'].cpu(), 'pred_pano_sem')
        sample.set_field(result['pano_inst'].cpu(), 'pred_pano_inst')
        sample.set_field(result['tracks'], 'pred_track_instances')
        if gaussians_of is not None and gaussians_of.gaussians is not None:
            sample.set_field(gaussian_predictions(gaussians_of.gaussians, b), 'pred_gaussians')
            if gaussians_of.occupancy is not None:
                sample.set_field(gaussians_of.occupancy[b].detach().cpu(), 'pred_occupancy')
    return samples
