"""The per-block converters in the form :data:`lags.release.checkpoint.BLOCKS` calls them:
``adapter(parts, variant) -> state dict relative to the block's module in our detector``, with
``parts`` = {released prefix: that prefix's keys, prefix removed}."""

from __future__ import annotations

from collections.abc import Mapping

from torch import Tensor

from .common import ReleasedKeyError
from .depth_net import convert_depth_net
from .ego_motion import convert_ego_motion
from .image import convert_img_backbone, convert_img_neck
from .st_reasoner import convert_st_reasoner
from .tracking_head import TOP_LEVEL_PREFIXES, convert_tracking_head
from .voxel_cnn import convert_voxel_backbone
from .voxel_transformer import convert_encoder

Parts = Mapping[str, Mapping[str, Tensor]]


def img_backbone(parts: Parts, variant) -> dict[str, Tensor]:
    return convert_img_backbone(parts['img_backbone.'], backbone=variant.backbone)


def img_neck(parts: Parts, variant) -> dict[str, Tensor]:
    return convert_img_neck(parts['img_neck.'])


def depth_net(parts: Parts, variant) -> dict[str, Tensor]:
    return convert_depth_net(parts['depth_net.'])


def voxel_backbone(parts: Parts, variant) -> dict[str, Tensor]:
    return convert_voxel_backbone(parts['voxel_backbone.'])


def refiner(parts: Parts, variant) -> dict[str, Tensor]:
    return convert_st_reasoner(parts['st_reasoner.'])


def encoder(parts: Parts, variant) -> dict[str, Tensor]:
    return convert_encoder(parts)


#: The streams SGE decodes into Gaussians (its release has no coarse Gaussian decoders).
SGE_DECODE_STREAMS = ('fine',)


def sge_encoder(parts: Parts, variant) -> dict[str, Tensor]:
    return convert_encoder(parts, decode_streams=SGE_DECODE_STREAMS)


def ego_motion(parts: Parts, variant) -> dict[str, Tensor]:
    return convert_ego_motion(parts['ego_motion_compensation.'])


def decoder(parts: Parts, variant) -> dict[str, Tensor]:
    head = parts['tracking_head.']
    top = {
        f'{prefix}{key}': value
        for prefix in TOP_LEVEL_PREFIXES
        for key, value in parts.get(prefix, {}).items()
    }
    if not head:
        raise ReleasedKeyError('tracking_head: no keys')
    return convert_tracking_head(head, top)
