"""Key mapping of the released model's voxel CNNs: ``voxel_backbone`` (ResNet3d) to :class:`VoxelFPN`,
and ``voxel_aggregate`` (3-D U-Net) + ``voxel_fuse`` + ``voxel_predictor`` to
:class:`LaGSVoxelAggregateFuse`.

The official volumes are (B, C, Z, Y, X), ours (B, C, X, Y, Z): every 3-D kernel (Conv3d
``[C_out, C_in, kz, ky, kx]``, ConvTranspose3d ``[C_in, C_out, kz, ky, kx]``) has its three spatial
axes reversed. Strides and paddings are the same on every axis, so nothing else changes.
"""

from __future__ import annotations

import re
from collections.abc import Mapping

from torch import Tensor

from .common import BN_ENTRIES as _BN
from .common import ReleasedKeyError, RenameRule, rename_keys


def to_xyz_kernel(weight: Tensor) -> Tensor:
    """A 3-D (transposed) convolution kernel ``[a, b, kz, ky, kx]`` -> ``[a, b, kx, ky, kz]``."""
    if weight.dim() != 5:
        raise ReleasedKeyError(f'expected a 5-D convolution kernel, got shape {tuple(weight.shape)}')
    return weight.permute(0, 1, 4, 3, 2).contiguous()


def _kernel(template: str):
    """A rule callable renaming by ``template`` and reversing the kernel's spatial axes."""

    def _convert(match: re.Match, value: Tensor) -> dict[str, Tensor]:
        return {match.expand(template): to_xyz_kernel(value)}

    return _convert


def convert_voxel_backbone(state: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """``voxel_backbone.*`` (prefix removed) -> :class:`VoxelFPN` keys.

    ``layers.i.j.{conv1,conv2}`` / ``norm1,norm2`` / ``downsample.{0,1}`` become
    ``stages.i.j.{conv1,conv2}.conv`` / ``.bn`` and ``stages.i.j.shortcut.{conv,bn}``. Build the
    VoxelFPN with ``shortcut_kernel=3, always_shortcut=True`` to receive them.
    """
    block = r'layers\.(\d+)\.(\d+)\.'
    ours = r'stages.\1.\2.'
    rules: list[RenameRule] = [
        (block + r'conv([12])\.weight', _kernel(ours + r'conv\3.conv.weight')),
        (block + r'norm([12])\.' + _BN, ours + r'conv\3.bn.\4'),
        (block + r'downsample\.0\.weight', _kernel(ours + 'shortcut.conv.weight')),
        (block + r'downsample\.1\.' + _BN, ours + r'shortcut.bn.\3'),
    ]
    return rename_keys(state, rules, block='voxel_backbone')


def convert_voxel_merge(
    aggregate_state: Mapping[str, Tensor],
    fuse_state: Mapping[str, Tensor],
    predictor_state: Mapping[str, Tensor],
) -> dict[str, Tensor]:
    """The three official blocks ``voxel_aggregate.*``, ``voxel_fuse.*`` and ``voxel_predictor.*`` (each
    with its own prefix removed) -> the keys of one :class:`LaGSVoxelAggregateFuse`.

    * ``voxel_aggregate.blocks.k`` for ``k < K`` (the up blocks, coarsest level first; ``K`` is the
      last block index, the 1x1x1 output conv ``blocks.K.0``) -> ``up_blocks.{K-1-k}`` (ours are
      indexed finest first): ``conv1/norm1`` -> ``0.conv/0.bn``, ``conv2/norm2`` -> ``1.conv/1.bn``;
      ``blocks.K.0`` -> ``output_conv.conv``.
    * ``voxel_fuse.0`` / ``.1`` / ``.3`` -> ``fuse.0.conv`` / ``fuse.0.bn`` / ``fuse.1.conv``.
    * ``voxel_predictor.0`` / ``.2`` -> ``predictor.hidden`` / ``predictor.logits``.
    """
    indices = {int(m.group(1)) for m in (re.match(r'blocks\.(\d+)\.', k) for k in aggregate_state) if m}
    if not indices:
        raise ReleasedKeyError(f'voxel_aggregate: no "blocks.N." keys in {sorted(aggregate_state)[:10]}')
    last = max(indices)
    rules: list[RenameRule] = []
    for k in range(last):
        for released, ours in ((1, 0), (2, 1)):  # conv1/norm1 -> Sequential 0, conv2/norm2 -> 1
            head = rf'blocks\.{k}\.'
            target = f'up_blocks.{last - 1 - k}.{ours}.'
            rules += [
                (head + rf'conv{released}\.weight', _kernel(target + 'conv.weight')),
                (head + rf'conv{released}\.bias', target + 'conv.bias'),
                (head + rf'norm{released}\.' + _BN, target + r'bn.\1'),
            ]
    rules += [
        (rf'blocks\.{last}\.0\.weight', _kernel('output_conv.conv.weight')),
        (rf'blocks\.{last}\.0\.bias', 'output_conv.conv.bias'),
    ]
    out = rename_keys(aggregate_state, rules, block='voxel_aggregate')
    fuse_rules: list[RenameRule] = [
        (r'0\.weight', _kernel('fuse.0.conv.weight')),
        (r'0\.bias', 'fuse.0.conv.bias'),
        (r'1\.' + _BN, r'fuse.0.bn.\1'),
        (r'3\.weight', _kernel('fuse.1.conv.weight')),
        (r'3\.bias', 'fuse.1.conv.bias'),
    ]
    predictor_rules: list[RenameRule] = [
        (r'0\.weight', _kernel('predictor.hidden.weight')),
        (r'0\.bias', 'predictor.hidden.bias'),
        (r'2\.weight', _kernel('predictor.logits.weight')),
        (r'2\.bias', 'predictor.logits.bias'),
    ]
    for name, state, block_rules in (
        ('voxel_fuse', fuse_state, fuse_rules),
        ('voxel_predictor', predictor_state, predictor_rules),
    ):
        part = rename_keys(state, block_rules, block=name)
        clash = out.keys() & part.keys()
        if clash:  # cannot happen with the rules above; guards later edits
            raise ReleasedKeyError(f'{name}: keys {sorted(clash)} already produced')
        out.update(part)
    return out
