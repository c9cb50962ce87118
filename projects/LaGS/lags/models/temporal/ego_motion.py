"""Ego-motion compensation (EMC) of SGE's temporal Gaussian memory.

Between two frames the ego vehicle moves; the remembered Gaussians are expressed in the previous
frame's grid frame and must be moved into the current one before they are decoded again. Three
variants, as in the release (``occupancy/gaussian/temporal/emc.py``):

- :class:`LaGSIdentityEMC` (release ``identity``, the "no EMC" ablation): a no-op, the Gaussians stay
  where they were in the previous frame's coordinates.
- :class:`LaGSGeometricEMC` (release ``geometric``): the rigid transform only; centres by ``T``,
  rotations composed with the ego rotation.
- :class:`LaGSFeatureAwareEMC` (release ``feature_aware``, the released models): the geometric part
  plus a FiLM-modulated, gated update of the query features from the per-Gaussian displacement and
  the global motion (190,017 parameters at the official sizes).

``prev2cur`` is ``inv(grid2global_cur) @ grid2global_prev`` (4, 4), float64 (see
:func:`lags.structures.relative_pose`); the geometry is evaluated in float64 and cast back to the
memory's dtype, because ego translations of metres applied in float32 lose sub-millimetre precision
that a hand computation would see.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from mmdet3d.registry import MODELS
from torch import Tensor, nn

from ...structures.gaussian_memory import LaGSGaussianMemory

#: spatial dimensions of a displacement / the size of the global motion context [|t|, angle].
_XYZ = 3
_GLOBAL_CONTEXT = 2


def check_prev2cur(prev2cur: Tensor) -> None:
    """Raises a clear error unless ``prev2cur`` is a finite (4, 4) rigid transform."""
    if not isinstance(prev2cur, Tensor) or prev2cur.shape != (4, 4):
        shape = tuple(prev2cur.shape) if isinstance(prev2cur, Tensor) else type(prev2cur).__name__
        raise ValueError(f'prev2cur must be a (4, 4) previous-to-current grid transform, got {shape}')
    if not torch.isfinite(prev2cur).all():
        raise ValueError(f'prev2cur has non-finite entries: {prev2cur.tolist()}')


def rotation_matrix_to_quaternion(rot: Tensor) -> Tensor:
    """(3, 3) rotation matrix -> (4,) unit quaternion (w, x, y, z), in the matrix's dtype.

    Shepperd's method: the largest of 4w^2, 4x^2, 4y^2, 4z^2 (read off the diagonal) is taken by a
    square root and the other three components from the off-diagonal sums / differences, which keeps
    the division away from zero. The component taken by the square root is positive (for a trace > 0
    that is w, as in the release).
    """
    if rot.shape != (3, 3):
        raise ValueError(f'rotation must be (3, 3), got {tuple(rot.shape)}')
    r = rot
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    # Off-diagonal combinations: antisymmetric part ~ w * (x, y, z), symmetric part ~ products.
    a_x, a_y, a_z = r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]
    s_xy, s_xz, s_yz = r[0, 1] + r[1, 0], r[0, 2] + r[2, 0], r[1, 2] + r[2, 1]
    if trace > 0:
        four_w = 2.0 * torch.sqrt(1.0 + trace)  # = 4 w
        q = torch.stack([0.25 * four_w, a_x / four_w, a_y / four_w, a_z / four_w])
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        four_x = 2.0 * torch.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = torch.stack([a_x / four_x, 0.25 * four_x, s_xy / four_x, s_xz / four_x])
    elif r[1, 1] > r[2, 2]:
        four_y = 2.0 * torch.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = torch.stack([a_y / four_y, s_xy / four_y, 0.25 * four_y, s_yz / four_y])
    else:
        four_z = 2.0 * torch.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = torch.stack([a_z / four_z, s_xz / four_z, s_yz / four_z, 0.25 * four_z])
    return F.normalize(q, dim=-1)


def quaternion_multiply(q1: Tensor, q2: Tensor) -> Tensor:
    """Hamilton product ``q1 (x) q2`` of (..., 4) quaternions (w, x, y, z), broadcast."""
    w1, x1, y1, z1 = q1.unbind(-1)
    w2, x2, y2, z2 = q2.unbind(-1)
    return torch.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        dim=-1,
    )


def motion_context(prev2cur: Tensor) -> Tensor:
    """The global motion context ``[|t| (m), rotation angle (rad)]`` (2,) of a (4, 4) transform.

    The angle is ``acos((tr R - 1) / 2)`` with the cosine clamped to [-1, 1] (rounding can push a
    near-identity rotation's cosine slightly above 1).
    """
    translation = prev2cur[:3, 3]
    cos_angle = ((prev2cur[0, 0] + prev2cur[1, 1] + prev2cur[2, 2] - 1.0) / 2.0).clamp(-1.0, 1.0)
    return torch.stack([translation.norm(), torch.acos(cos_angle)])


class _EgoMotionCompensation(nn.Module):
    """Interface: ``forward(memory, prev2cur) -> memory`` in the current frame."""

    def forward(self, memory: LaGSGaussianMemory, prev2cur: Tensor) -> LaGSGaussianMemory:
        raise NotImplementedError


@MODELS.register_module()
class LaGSIdentityEMC(_EgoMotionCompensation):
    """No ego-motion compensation (release ``emc.type: identity``, the ``no_emc`` ablation).

    The memory is returned unchanged: the Gaussians keep their previous-frame coordinates. No
    parameters.
    """

    def forward(self, memory: LaGSGaussianMemory, prev2cur: Tensor) -> LaGSGaussianMemory:
        """Args: memory (P Gaussians), prev2cur (4, 4) (checked, otherwise unused). Returns memory."""
        check_prev2cur(prev2cur)
        return memory


@MODELS.register_module()
class LaGSGeometricEMC(_EgoMotionCompensation):
    """Rigid ego-motion compensation (release ``emc.type: geometric``). No parameters.

    ``means' = R means + t``; ``rotations' = normalize(q_R (x) rotations)``; query, scales, opacities,
    logits and the bookkeeping fields are unchanged.
    """

    def transform_means(self, means: Tensor, prev2cur: Tensor) -> Tensor:
        """(P, 3) metres in the previous grid frame -> (P, 3) in the current one (float64 maths)."""
        pose = prev2cur.to(device=means.device, dtype=torch.float64)
        return (means.double() @ pose[:3, :3].T + pose[:3, 3]).to(means.dtype)

    def transform_rotations(self, rotations: Tensor, prev2cur: Tensor) -> Tensor:
        """(P, 4) unit quaternions (w, x, y, z) -> ``normalize(q_ego (x) q)`` (P, 4)."""
        pose = prev2cur.to(device=rotations.device, dtype=torch.float64)
        q_ego = rotation_matrix_to_quaternion(pose[:3, :3])
        return F.normalize(quaternion_multiply(q_ego, rotations.double()), dim=-1).to(rotations.dtype)

    def forward(self, memory: LaGSGaussianMemory, prev2cur: Tensor) -> LaGSGaussianMemory:
        """Args: memory (P Gaussians, previous frame); prev2cur (4, 4). Returns the moved memory."""
        check_prev2cur(prev2cur)
        return memory.replace(
            means=self.transform_means(memory.means, prev2cur),
            rotations=self.transform_rotations(memory.rotations, prev2cur),
        )


@MODELS.register_module()
class LaGSFeatureAwareEMC(_EgoMotionCompensation):
    """Feature-aware ego-motion compensation (release ``emc.type: feature_aware``).

    Geometry as :class:`LaGSGeometricEMC` (child ``geometric_emc``), then the queries are updated::

        d      = T p - p                            (P, 3) displacement of each Gaussian, metres
        m      = motion_encoder(d)                  (P, H)  Linear 3->H, ReLU, Linear H->H
        g      = global_motion_encoder([|t|, ang])  (H,)    Linear 2->H, ReLU, Linear H->H
        gamma, beta = film_generator(g).split(C)    (C,) each, Linear H->2C
        delta  = feature_update([q, m])             (P, C)  Linear C+H->C, ReLU, Linear C->C
        q'     = q + sigmoid(update_gate) * (gamma * delta + beta)

    ``p`` is the previous-frame centre (the release's query coordinates, which its
    ``reconcile_coords: true`` sets to the decoded centres). Attribute names are the release's, so the
    state_dict keys are ``update_gate`` (0-d) then ``motion_encoder.{0,2}``,
    ``global_motion_encoder.{0,2}``, ``film_generator``, ``feature_update.{0,2}``.

    Init (release ``_init_weights``): every Linear weight ~ N(0, ``init_scale``), biases 0, the
    gamma half of ``film_generator.bias`` = 1, ``update_gate`` = 0. Note ``sigmoid(0) = 0.5``: the
    feature update is *not* zero at init. For zero motion (``T = I``) gamma = 1 and beta = 0 exactly
    (zero biases), so ``q' = q + 0.5 * feature_update([q, 0])``.

    Args:
        embed_dims: C, the query width (official 256).
        motion_hidden_dims: H, the motion encoders' width (official 64).
        init_scale: standard deviation of the initial Linear weights (official 0.1).
    """

    def __init__(self, embed_dims: int = 256, motion_hidden_dims: int = 64, init_scale: float = 0.1) -> None:
        super().__init__()
        if embed_dims <= 0 or motion_hidden_dims <= 0:
            raise ValueError(
                f'embed_dims and motion_hidden_dims must be positive, got {embed_dims}, {motion_hidden_dims}'
            )
        if init_scale < 0:
            raise ValueError(f'init_scale must be >= 0, got {init_scale}')
        self.embed_dims = embed_dims
        self.init_scale = init_scale
        # Construction order is the release's (so a seeded build draws the same weights); the
        # state_dict lists a module's own parameters (update_gate) before its children's anyway.
        self.geometric_emc = LaGSGeometricEMC()
        self.motion_encoder = nn.Sequential(
            nn.Linear(_XYZ, motion_hidden_dims), nn.ReLU(), nn.Linear(motion_hidden_dims, motion_hidden_dims)
        )
        self.global_motion_encoder = nn.Sequential(
            nn.Linear(_GLOBAL_CONTEXT, motion_hidden_dims),
            nn.ReLU(),
            nn.Linear(motion_hidden_dims, motion_hidden_dims),
        )
        self.film_generator = nn.Linear(motion_hidden_dims, 2 * embed_dims)
        self.feature_update = nn.Sequential(
            nn.Linear(embed_dims + motion_hidden_dims, embed_dims),
            nn.ReLU(),
            nn.Linear(embed_dims, embed_dims),
        )
        self.update_gate = nn.Parameter(torch.tensor(0.0))
        self.init_weights()

    def init_weights(self) -> None:
        """The release's init: N(0, init_scale) weights, zero biases, gamma bias 1, gate 0."""
        for seq in (self.motion_encoder, self.global_motion_encoder, self.feature_update):
            for layer in seq:
                if isinstance(layer, nn.Linear):
                    nn.init.normal_(layer.weight, mean=0.0, std=self.init_scale)
                    nn.init.zeros_(layer.bias)
        nn.init.normal_(self.film_generator.weight, mean=0.0, std=self.init_scale)
        nn.init.zeros_(self.film_generator.bias)
        with torch.no_grad():
            self.film_generator.bias[: self.embed_dims] = 1.0  # gamma = 1: identity modulation
            self.update_gate.zero_()

    def film(self, prev2cur: Tensor, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        """(gamma, beta), each (C,), from the global motion context of ``prev2cur``."""
        context = motion_context(prev2cur.double()).to(device=self.update_gate.device, dtype=dtype)
        gamma, beta = self.film_generator(self.global_motion_encoder(context)).split(self.embed_dims, -1)
        return gamma, beta

    def feature_delta(self, memory: LaGSGaussianMemory, prev2cur: Tensor) -> Tensor:
        """``gamma * feature_update([q, motion_encoder(T p - p)]) + beta`` (P, C), before the gate."""
        query = memory.query
        if query.shape[1] != self.embed_dims:
            raise ValueError(f'memory.query must be (P, {self.embed_dims}), got {tuple(query.shape)}')
        means = memory.means.double()
        moved = self.geometric_emc.transform_means(means, prev2cur)
        displacement = (moved - means).to(query.dtype)  # float64 difference: exact for small moves
        motion = self.motion_encoder(displacement)
        delta = self.feature_update(torch.cat([query, motion], dim=-1))
        gamma, beta = self.film(prev2cur, query.dtype)
        return gamma * delta + beta

    def forward(self, memory: LaGSGaussianMemory, prev2cur: Tensor) -> LaGSGaussianMemory:
        """Args: memory (P Gaussians, previous frame, query (P, C)); prev2cur (4, 4).

        Returns:
            The memory in the current frame with moved means / rotations and updated queries.
        """
        check_prev2cur(prev2cur)
        moved = self.geometric_emc(memory, prev2cur)
        gate = torch.sigmoid(self.update_gate)
        return moved.replace(query=memory.query + gate * self.feature_delta(memory, prev2cur))
