"""Key mapping of the released SGE ``ego_motion_compensation.`` block (feature-aware ego-motion
compensation) onto :class:`lags.models.temporal.LaGSFeatureAwareEMC` (``encoder.ego_motion``).

Our module keeps the release's attribute names, so every key maps onto itself: ``update_gate`` (a 0-d
parameter), ``motion_encoder.{0,2}``, ``global_motion_encoder.{0,2}``, ``film_generator``,
``feature_update.{0,2}`` (weights and biases). Nothing is reshaped. The block's non-persistent
``geometric_emc.voxel_range`` is not in a checkpoint.
"""

from __future__ import annotations

from collections.abc import Mapping

from torch import Tensor

from .common import ReleasedKeyError, rename_keys

_RULES = [
    (r'update_gate', 'update_gate'),
    (r'((?:motion_encoder|global_motion_encoder|feature_update)\.[02]\.(?:weight|bias))', r'\1'),
    (r'(film_generator\.(?:weight|bias))', r'\1'),
]


def convert_ego_motion(state: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """``ego_motion_compensation.*`` tensors (prefix removed) -> ``LaGSFeatureAwareEMC``'s state dict.

    Raises:
        ReleasedKeyError: a key outside the block's layout, or an ``update_gate`` that is not 0-d.
    """
    gate = state.get('update_gate')
    if gate is not None and gate.dim() != 0:
        raise ReleasedKeyError(
            f'ego_motion_compensation.update_gate must be a 0-d tensor, got shape {tuple(gate.shape)}'
        )
    return rename_keys(state, _RULES, block='ego_motion_compensation')
