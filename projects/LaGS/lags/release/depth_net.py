"""Key mapping of the released ``depth_net.`` block onto :class:`CameraAwareDepthNet`."""

from __future__ import annotations

from collections.abc import Mapping

from torch import Tensor

from .common import BN_ENTRIES as _BN
from .common import RenameRule, rename_keys

_GATES = {'depth': 'depth_gate', 'context': 'context_gate'}

#: Official key (``depth_net.`` removed) -> ours (relative to the module). No tensor is reshaped.
DEPTH_NET_RULES: list[RenameRule] = [
    (r'reduce_conv\.0\.(weight|bias)', r'stem.conv.\1'),
    (rf'reduce_conv\.1\.{_BN}', r'stem.bn.\1'),
    (rf'bn\.{_BN}', r'camera_norm.\1'),
    # Camera MLP (fc1, ReLU, fc2) and SE gate (conv_reduce, ReLU, conv_expand) of each branch.
    (r'(depth|context)_mlp\.fc1\.(weight|bias)', lambda m, t: {f'{_GATES[m[1]]}.mlp.0.{m[2]}': t}),
    (r'(depth|context)_mlp\.fc2\.(weight|bias)', lambda m, t: {f'{_GATES[m[1]]}.mlp.2.{m[2]}': t}),
    (r'(depth|context)_se\.conv_reduce\.(weight|bias)', lambda m, t: {f'{_GATES[m[1]]}.squeeze.{m[2]}': t}),
    (r'(depth|context)_se\.conv_expand\.(weight|bias)', lambda m, t: {f'{_GATES[m[1]]}.excite.{m[2]}': t}),
    (r'context_conv\.(weight|bias)', r'context_conv.\1'),
    # depth_conv = Sequential(BasicBlock x3, Aspp, Conv2d): indices 0-2, 3, 4.
    (r'depth_conv\.([0-2])\.conv([12])\.weight', r'depth_blocks.\1.conv\2.weight'),
    (rf'depth_conv\.([0-2])\.norm([12])\.{_BN}', r'depth_blocks.\1.bn\2.\3'),
    (r'depth_conv\.3\.aspp_blocks\.(\d+)\.conv\.weight', r'aspp.branches.\1.conv.weight'),
    (rf'depth_conv\.3\.aspp_blocks\.(\d+)\.norm\.{_BN}', r'aspp.branches.\1.bn.\2'),
    (r'depth_conv\.3\.global_avg_pool\.1\.weight', r'aspp.image_pool.conv.weight'),
    (rf'depth_conv\.3\.global_avg_pool\.2\.{_BN}', r'aspp.image_pool.bn.\1'),
    (r'depth_conv\.3\.out_conv\.0\.weight', r'aspp.fuse.conv.weight'),
    (rf'depth_conv\.3\.out_conv\.1\.{_BN}', r'aspp.fuse.bn.\1'),
    (r'depth_conv\.4\.(weight|bias)', r'depth_conv.\1'),
]


def convert_depth_net(state: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """Official ``depth_net.*`` entries (prefix removed) -> :class:`CameraAwareDepthNet` state dict.

    Covers the released configuration (3 residual blocks, ASPP as ``depth_conv.3``, the output conv
    as ``depth_conv.4``). Raises ``ReleasedKeyError`` on any key the mapping does not know.
    """
    return rename_keys(state, DEPTH_NET_RULES, block='depth_net')
