"""SGE's ego-motion compensation against float64 hand computations and the official manifest."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from mmdet3d.registry import MODELS

import lags.models  # noqa: F401  (registration)
from lags.models.temporal.ego_motion import (
    LaGSFeatureAwareEMC,
    LaGSGeometricEMC,
    LaGSIdentityEMC,
    motion_context,
    rotation_matrix_to_quaternion,
)
from lags.ops.gaussian_splat import quaternion_to_rotation
from lags.structures import LaGSGaussianMemory
from tests.models.temporal._official import entries_under, load_sge_manifest

EMBED, HIDDEN, CLASSES = 16, 8, 4
F64 = torch.float64


def transform(yaw: float = 0.0, translation=(0.0, 0.0, 0.0), rot: torch.Tensor | None = None) -> torch.Tensor:
    """(4, 4) float64 prev2cur: rotation about z by ``yaw`` (or ``rot``) then ``translation``."""
    m = torch.eye(4, dtype=F64)
    if rot is None:
        c, s = math.cos(yaw), math.sin(yaw)
        rot = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=F64)
    m[:3, :3] = rot
    m[:3, 3] = torch.tensor(translation, dtype=F64)
    return m


def axis_angle(axis, angle: float) -> torch.Tensor:
    """(3, 3) float64 Rodrigues rotation."""
    k = F.normalize(torch.tensor(axis, dtype=F64), dim=0)
    kx = torch.tensor([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]], dtype=F64)
    return torch.eye(3, dtype=F64) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx


def memory(num: int = 6, embed: int = EMBED, dtype: torch.dtype = F64, seed: int = 0) -> LaGSGaussianMemory:
    g = torch.Generator().manual_seed(seed)
    return LaGSGaussianMemory.fresh(
        query=torch.randn(num, embed, generator=g, dtype=dtype),
        means=(torch.rand(num, 3, generator=g, dtype=dtype) - 0.5) * 60.0,
        scales=torch.rand(num, 3, generator=g, dtype=dtype) + 0.1,
        rotations=F.normalize(torch.randn(num, 4, generator=g, dtype=dtype), dim=-1),
        opacities=torch.rand(num, generator=g, dtype=dtype),
        logits=torch.randn(num, CLASSES, generator=g, dtype=dtype),
    )


# ---------------------------------------------------------------------------------------- geometry
def test_pure_translation_moves_means_only():
    mem = memory()
    t = (2.5, -1.0, 0.3)
    out = LaGSGeometricEMC()(mem, transform(translation=t))
    torch.testing.assert_close(out.means, mem.means + torch.tensor(t, dtype=F64), rtol=0, atol=1e-12)
    torch.testing.assert_close(out.rotations, mem.rotations, rtol=0, atol=1e-15)
    for name in ('query', 'scales', 'opacities', 'logits', 'age', 'confidence', 'ids'):
        assert torch.equal(getattr(out, name), getattr(mem, name)), name


@pytest.mark.parametrize('dtype', [F64, torch.float32])
def test_pure_rotation_hand_computed(dtype):
    yaw = 0.3
    mem = memory(dtype=dtype)
    out = LaGSGeometricEMC()(mem, transform(yaw))
    x, y, z = mem.means.double().unbind(-1)
    c, s = math.cos(yaw), math.sin(yaw)
    expected_means = torch.stack([c * x - s * y, s * x + c * y, z], -1)
    # q_T = (cos(yaw/2), 0, 0, sin(yaw/2)); q_T (x) (w, x, y, z) by hand:
    a, b = math.cos(yaw / 2), math.sin(yaw / 2)
    qw, qx, qy, qz = mem.rotations.double().unbind(-1)
    expected_rot = torch.stack([a * qw - b * qz, a * qx - b * qy, a * qy + b * qx, a * qz + b * qw], -1)
    tol = dict(rtol=0, atol=1e-12) if dtype == F64 else dict(rtol=1e-6, atol=1e-5)
    assert out.means.dtype == dtype and out.rotations.dtype == dtype
    torch.testing.assert_close(out.means.double(), expected_means, **tol)
    torch.testing.assert_close(out.rotations.double(), expected_rot, **tol)


def test_general_motion_rotates_the_gaussian_frames():
    rot = axis_angle((0.3, -1.0, 2.0), 1.1)
    prev2cur = transform(rot=rot, translation=(4.0, 1.0, -0.5))
    mem = memory()
    out = LaGSGeometricEMC()(mem, prev2cur)
    torch.testing.assert_close(out.means, mem.means @ rot.T + prev2cur[:3, 3], rtol=0, atol=1e-12)
    torch.testing.assert_close(
        quaternion_to_rotation(out.rotations), rot @ quaternion_to_rotation(mem.rotations), rtol=0, atol=1e-12
    )
    torch.testing.assert_close(
        out.rotations.norm(dim=-1), torch.ones(len(mem), dtype=F64), rtol=0, atol=1e-15
    )


@pytest.mark.parametrize(
    ('rot', 'expected'),
    [
        (axis_angle((0, 0, 1), 0.4), (math.cos(0.2), 0.0, 0.0, math.sin(0.2))),  # trace > 0: w branch
        (torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=F64)), (0.0, 1.0, 0.0, 0.0)),  # x branch
        (torch.diag(torch.tensor([-1.0, 1.0, -1.0], dtype=F64)), (0.0, 0.0, 1.0, 0.0)),  # y branch
        (torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=F64)), (0.0, 0.0, 0.0, 1.0)),  # z branch
    ],
)
def test_rotation_matrix_to_quaternion_branches(rot, expected):
    q = rotation_matrix_to_quaternion(rot)
    torch.testing.assert_close(q, torch.tensor(expected, dtype=F64), rtol=0, atol=1e-12)
    torch.testing.assert_close(quaternion_to_rotation(q), rot, rtol=0, atol=1e-12)


def test_rotation_matrix_to_quaternion_large_angle():
    axis, angle = (1.0, 2.0, 3.0), 2.5  # trace < 0
    q = rotation_matrix_to_quaternion(axis_angle(axis, angle))
    k = F.normalize(torch.tensor(axis, dtype=F64), dim=0)
    expected = torch.cat([torch.tensor([math.cos(angle / 2)], dtype=F64), math.sin(angle / 2) * k])
    torch.testing.assert_close(q * torch.sign(q[1]), expected, rtol=0, atol=1e-12)  # up to sign


def test_identity_emc_is_a_no_op():
    mem = memory()
    assert LaGSIdentityEMC()(mem, transform(0.7, (3.0, 2.0, 1.0))) is mem
    assert not list(LaGSIdentityEMC().state_dict()) and not list(LaGSGeometricEMC().state_dict())


def test_bad_transform_is_named():
    mem = memory()
    for emc in (LaGSIdentityEMC(), LaGSGeometricEMC(), LaGSFeatureAwareEMC(EMBED, HIDDEN)):
        with pytest.raises(ValueError, match=r'prev2cur must be a \(4, 4\)'):
            emc(mem, torch.eye(3, dtype=F64))
        bad = transform()
        bad[0, 3] = float('nan')
        with pytest.raises(ValueError, match='non-finite'):
            emc(mem, bad)


def test_registered():
    assert isinstance(MODELS.build(dict(type='LaGSIdentityEMC')), LaGSIdentityEMC)
    assert isinstance(MODELS.build(dict(type='LaGSGeometricEMC')), LaGSGeometricEMC)
    emc = MODELS.build(dict(type='LaGSFeatureAwareEMC', embed_dims=EMBED, motion_hidden_dims=HIDDEN))
    assert isinstance(emc, LaGSFeatureAwareEMC) and emc.embed_dims == EMBED


# ----------------------------------------------------------------------------------- feature part
def hand_feature_query(
    emc: LaGSFeatureAwareEMC, mem: LaGSGaussianMemory, prev2cur: torch.Tensor
) -> torch.Tensor:
    """The feature-aware update written out with explicit float64 matmuls of the module's weights."""
    p = {k: v.detach().double() for k, v in emc.state_dict().items()}

    def lin(x, name):
        return x @ p[f'{name}.weight'].T + p[f'{name}.bias']

    rot, t = prev2cur[:3, :3], prev2cur[:3, 3]
    pos = mem.means.double()
    disp = pos @ rot.T + t - pos
    motion = lin(torch.relu(lin(disp, 'motion_encoder.0')), 'motion_encoder.2')
    angle = math.acos(max(-1.0, min(1.0, (float(torch.trace(rot)) - 1.0) / 2.0)))
    ctx = torch.tensor([float(t.norm()), angle], dtype=F64)
    film = lin(
        lin(torch.relu(lin(ctx, 'global_motion_encoder.0')), 'global_motion_encoder.2'), 'film_generator'
    )
    gamma, beta = film[: emc.embed_dims], film[emc.embed_dims :]
    delta = lin(
        torch.relu(lin(torch.cat([mem.query.double(), motion], -1), 'feature_update.0')), 'feature_update.2'
    )
    gate = 1.0 / (1.0 + math.exp(-float(p['update_gate'])))
    return mem.query.double() + gate * (gamma * delta + beta)


def test_feature_part_hand_computed_general_motion():
    torch.manual_seed(0)
    emc = LaGSFeatureAwareEMC(EMBED, HIDDEN).double()
    with torch.no_grad():  # move off the init so every bias and the gate take part
        for prm in emc.parameters():
            prm.add_(0.1 * torch.randn_like(prm))
    prev2cur = transform(rot=axis_angle((0.2, 0.1, 1.0), 0.25), translation=(1.5, -0.4, 0.1))
    mem = memory()
    out = emc(mem, prev2cur)
    torch.testing.assert_close(out.query, hand_feature_query(emc, mem, prev2cur), rtol=0, atol=1e-10)
    # The geometric part is the rigid one, untouched by the features.
    geo = LaGSGeometricEMC()(mem, prev2cur)
    assert torch.equal(out.means, geo.means) and torch.equal(out.rotations, geo.rotations)


def test_motion_context_of_a_pure_yaw_and_translation():
    ctx = motion_context(transform(0.25, (3.0, 4.0, 0.0)))
    torch.testing.assert_close(ctx, torch.tensor([5.0, 0.25], dtype=F64), rtol=0, atol=1e-12)
    torch.testing.assert_close(motion_context(transform()), torch.zeros(2, dtype=F64), rtol=0, atol=0)


def test_init_zero_motion_is_half_the_feature_update():
    """At the release init gamma = 1 and beta = 0 for zero motion, but the gate is sigmoid(0) = 0.5,
    so the feature part is *not* zero: ``q' = q + 0.5 * feature_update([q, 0])``."""
    torch.manual_seed(0)
    emc = LaGSFeatureAwareEMC(EMBED, HIDDEN).double()
    gamma, beta = emc.film(transform(), F64)
    assert torch.equal(gamma, torch.ones(EMBED, dtype=F64)) and torch.equal(
        beta, torch.zeros(EMBED, dtype=F64)
    )
    mem = memory()
    out = emc(mem, transform())
    w0 = emc.feature_update[0].weight.detach()
    w2 = emc.feature_update[2].weight.detach()
    expected = mem.query + 0.5 * (torch.relu(mem.query @ w0[:, :EMBED].T) @ w2.T)
    torch.testing.assert_close(out.query, expected, rtol=0, atol=1e-12)
    assert (out.query - mem.query).abs().max() > 1e-3
    assert torch.equal(out.means, mem.means)


def test_closed_gate_leaves_the_features_unchanged():
    emc = LaGSFeatureAwareEMC(EMBED, HIDDEN).double()
    with torch.no_grad():
        emc.update_gate.fill_(float('-inf'))  # sigmoid(-inf) = 0
    mem = memory()
    out = emc(mem, transform(0.4, (2.0, 1.0, 0.0)))
    assert torch.equal(out.query, mem.query)


def test_release_init():
    torch.manual_seed(0)
    emc = LaGSFeatureAwareEMC()  # official sizes
    assert emc.update_gate.shape == () and float(emc.update_gate.detach()) == 0.0
    for name, prm in emc.state_dict().items():  # detached tensors
        if name == 'film_generator.bias':
            assert torch.equal(prm[:256], torch.ones(256)) and torch.equal(prm[256:], torch.zeros(256))
        elif name.endswith('bias'):
            assert torch.equal(prm, torch.zeros_like(prm)), name
        elif name.endswith('weight'):
            assert abs(float(prm.std()) - 0.1) < (0.01 if prm.numel() > 4000 else 0.03), name
            assert abs(float(prm.mean())) < 0.02, name
    with torch.no_grad():
        emc.update_gate.fill_(1.0)
        emc.feature_update[0].bias.fill_(1.0)
    emc.init_weights()
    assert float(emc.update_gate.detach()) == 0.0 and torch.equal(
        emc.feature_update[0].bias, torch.zeros(256)
    )


def test_float32_and_gradients_reach_every_parameter():
    emc = LaGSFeatureAwareEMC(EMBED, HIDDEN)
    mem = memory(dtype=torch.float32)
    out = emc(mem, transform(0.3, (1.0, 2.0, 0.5)))
    assert out.query.dtype == torch.float32 and out.means.dtype == torch.float32
    out.query.square().sum().backward()
    for name, prm in emc.named_parameters():
        assert prm.grad is not None and prm.grad.abs().sum() > 0, name
    empty = LaGSGaussianMemory.empty(EMBED, CLASSES)
    assert len(emc(empty, transform(0.3, (1.0, 2.0, 0.5)))) == 0


def test_query_width_is_checked():
    with pytest.raises(ValueError, match=r'memory.query must be \(P, 16\)'):
        LaGSFeatureAwareEMC(EMBED, HIDDEN).double()(memory(embed=EMBED + 1), transform())


# ---------------------------------------------------------------------------- official manifest
def test_state_dict_equals_the_official_manifest():
    manifest = load_sge_manifest()
    official = entries_under(manifest, 'ego_motion_compensation.')
    ours = [(k, tuple(v.shape)) for k, v in LaGSFeatureAwareEMC().state_dict().items()]
    assert len(official) == 15
    assert ours == official  # names, shapes and order
    assert {e['dtype'] for e in manifest['entries'] if e['name'].startswith('ego_motion_compensation.')} == {
        'float32'
    }
    assert sum(p.numel() for p in LaGSFeatureAwareEMC().parameters()) == 190_017
