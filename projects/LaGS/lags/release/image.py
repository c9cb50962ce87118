"""Key mappings of the released image blocks: ``img_backbone.`` (VoVNet-99-eSE or mmdet ResNet-50) and
``img_neck.`` (the authors' FPN) onto :class:`VoVNetV2` / ``mmdet.ResNet`` and :class:`LaGSFPN`."""

from __future__ import annotations

import re
from collections.abc import Mapping

from torch import Tensor

from .common import BN_ENTRIES as _BN
from .common import ReleasedKeyError, RenameRule, rename_keys

_CONV_OR_NORM = rf'(conv\.weight|norm\.{_BN})'
#: Official stages ``stages.0 .. 3`` are VoVNet ``stage2 .. stage5``; blocks / stem layers count from 1.
_FIRST_STAGE = 2


def _vovnet_stem(match: re.Match, value: Tensor) -> dict[str, Tensor]:
    layer = int(match[1]) + 1
    part, rest = match[2].split('.', 1)
    return {f'stem.stem_{layer}/{part}.{rest}': value}


def _osa_name(match: re.Match) -> tuple[str, str]:
    stage = int(match[1]) + _FIRST_STAGE
    block = f'OSA{stage}_{int(match[2]) + 1}'
    return f'stage{stage}.{block}', block


def _vovnet_layer(match: re.Match, value: Tensor) -> dict[str, Tensor]:
    path, block = _osa_name(match)
    part, rest = match[4].split('.', 1)
    return {f'{path}.layers.{match[3]}.{block}_{match[3]}/{part}.{rest}': value}


def _vovnet_concat(match: re.Match, value: Tensor) -> dict[str, Tensor]:
    path, block = _osa_name(match)
    part, rest = match[3].split('.', 1)
    return {f'{path}.concat.{block}_concat/{part}.{rest}': value}


def _vovnet_ese(match: re.Match, value: Tensor) -> dict[str, Tensor]:
    path, _ = _osa_name(match)
    return {f'{path}.ese.fc.{match[3]}': value}


#: Official VoVNet (``stem.i``, ``stages.s.blocks.b.{layers.l, conv_concat, se_block}``) -> ours
#: (the published-checkpoint naming of :class:`VoVNetV2`). Depthwise variants (``conv_reduce``,
#: ``conv_dw`` / ``conv_pw``) are not used by the released models and are rejected.
VOVNET_RULES: list[RenameRule] = [
    (rf'stem\.(\d)\.{_CONV_OR_NORM}', _vovnet_stem),
    (rf'stages\.(\d)\.blocks\.(\d+)\.layers\.(\d+)\.{_CONV_OR_NORM}', _vovnet_layer),
    (rf'stages\.(\d)\.blocks\.(\d+)\.conv_concat\.{_CONV_OR_NORM}', _vovnet_concat),
    (r'stages\.(\d)\.blocks\.(\d+)\.se_block\.fc\.(weight|bias)', _vovnet_ese),
]

#: The official R50 *is* mmdet's ResNet (pytorch style): identical names, listed so that any key
#: outside a ResNet-50 state dict (e.g. a classifier ``fc``) is rejected.
RESNET_RULES: list[RenameRule] = [
    (r'conv1\.weight', r'conv1.weight'),
    (rf'bn1\.{_BN}', r'bn1.\1'),
    (r'(layer[1-4]\.\d+\.conv[1-3]\.weight)', r'\1'),
    (rf'(layer[1-4]\.\d+\.bn[1-3]\.{_BN})', r'\1'),
    (r'(layer[1-4]\.0\.downsample\.0\.weight)', r'\1'),
    (rf'(layer[1-4]\.0\.downsample\.1\.{_BN})', r'\1'),
]

IMG_BACKBONE_RULES = {'v99': VOVNET_RULES, 'r50': RESNET_RULES}

#: Official FPN ``lateral_layers.i`` / ``out_layers.j`` -> :class:`LaGSFPN`; ``j`` indexes the
#: returned levels in both.
IMG_NECK_RULES: list[RenameRule] = [
    (r'lateral_layers\.(\d+)\.(weight|bias)', r'lateral_convs.\1.\2'),
    (r'out_layers\.(\d+)\.(weight|bias)', r'output_convs.\1.\2'),
]


def convert_img_backbone(state: Mapping[str, Tensor], backbone: str = 'v99') -> dict[str, Tensor]:
    """Official ``img_backbone.*`` entries (prefix removed) -> our backbone's state dict.

    Args:
        state: the official entries.
        backbone: ``'v99'`` (-> ``VoVNetV2(depth=99)``) or ``'r50'`` (-> ``mmdet.ResNet(depth=50)``).

    Raises:
        ValueError: an unknown ``backbone``.
        ReleasedKeyError: a key the mapping does not know.
    """
    if backbone not in IMG_BACKBONE_RULES:
        raise ValueError(
            f'convert_img_backbone: backbone {backbone!r} is unknown; allowed: {tuple(IMG_BACKBONE_RULES)}'
        )
    return rename_keys(state, IMG_BACKBONE_RULES[backbone], block=f'img_backbone ({backbone})')


def convert_img_neck(state: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """Official ``img_neck.*`` entries (prefix removed) -> :class:`LaGSFPN` state dict.

    Raises:
        ReleasedKeyError: a key the mapping does not know.
    """
    return rename_keys(state, IMG_NECK_RULES, block='img_neck')


__all__ = ['ReleasedKeyError', 'convert_img_backbone', 'convert_img_neck']
