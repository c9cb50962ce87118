"""The opacity-based confidence update against hand-computed values."""

from __future__ import annotations

import pytest
import torch
from mmdet3d.registry import MODELS

import lags.models  # noqa: F401  (registration)
from lags.models.temporal import NUSCENES_MOVABLE_CLASSES, WAYMO_MOVABLE_CLASSES, LaGSOpacityConfidence
from lags.structures import LaGSGaussianMemory
from tests.models.temporal._official import load_sge_manifest, non_persistent

NUM_CLASSES = 17  # Occ3D-nuScenes Gaussian classes (free excluded)

# (centre m, opacity, in_fov, confidence before, argmax class) -> confidence after, by hand with
# alpha 0.8, decay 0.1, depth_scale 20:
#   c + 0.8 * opacity / (1 + |centre| / 20) * fov * (1 - c), then x0.9 if movable.
CASES = [
    ((12.0, 16.0, 0.0), 0.6, True, 0.25, 0, 0.25 + 0.8 * 0.6 * 0.5 * 0.75),  # static: 0.43
    ((12.0, 16.0, 0.0), 0.6, False, 0.25, 0, 0.25),  # out of view: kept exactly
    ((0.0, 0.0, 0.0), 0.5, True, 0.0, 4, 0.8 * 0.5 * 0.9),  # fresh car: 0.36
    ((5.0, 0.0, 0.0), 0.9, False, 0.5, 7, 0.5 * 0.9),  # pedestrian out of view: only the decay
    ((0.0, 0.0, 60.0), 1.0, True, 0.9, 8, 0.9 + 0.8 * 0.25 * 0.1),  # traffic cone (static): 0.92
    ((3.0, 4.0, 0.0), 0.0, True, 0.7, 10, 0.7 * 0.9),  # transparent truck
]


def case_memory(dtype: torch.dtype = torch.float64) -> tuple[LaGSGaussianMemory, torch.Tensor]:
    num = len(CASES)
    logits = torch.full((num, NUM_CLASSES), -5.0, dtype=dtype)
    logits[torch.arange(num), torch.tensor([c[4] for c in CASES])] = 3.0
    mem = LaGSGaussianMemory.fresh(
        query=torch.zeros(num, 4, dtype=dtype),
        means=torch.tensor([c[0] for c in CASES], dtype=dtype),
        scales=torch.ones(num, 3, dtype=dtype),
        rotations=torch.tensor([[1.0, 0.0, 0.0, 0.0]] * num, dtype=dtype),
        opacities=torch.tensor([c[1] for c in CASES], dtype=dtype),
        logits=logits,
    ).replace(confidence=torch.tensor([c[3] for c in CASES], dtype=dtype))
    return mem, torch.tensor([c[2] for c in CASES])


@pytest.mark.parametrize('dtype', [torch.float64, torch.float32])
def test_confidence_update_by_hand(dtype):
    mem, in_fov = case_memory(dtype)
    out = LaGSOpacityConfidence(num_classes=17)(mem, in_fov)
    expected = torch.tensor([c[5] for c in CASES], dtype=dtype)
    tol = dict(rtol=0, atol=1e-12) if dtype == torch.float64 else dict(rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(out.confidence, expected, **tol)
    assert out.confidence[1] == mem.confidence[1]  # out of view and static: unchanged, bit for bit
    for name in ('query', 'means', 'opacities', 'logits', 'age', 'ids'):
        assert torch.equal(getattr(out, name), getattr(mem, name)), name


def test_repeated_observation_approaches_one():
    mem, in_fov = case_memory()
    conf = LaGSOpacityConfidence(num_classes=17, decay_rate=0.0)
    for _ in range(60):
        mem = conf(mem, torch.ones_like(in_fov))
    # Opaque static Gaussians saturate; the transparent one never gains.
    assert mem.confidence[0] > 0.999 and mem.confidence[4] > 0.999
    assert mem.confidence[5] == 0.7


def test_global_decay_option():
    mem, in_fov = case_memory()
    out = LaGSOpacityConfidence(num_classes=17, global_decay_rate=0.5)(mem, in_fov)
    assert float(out.confidence[1]) == pytest.approx(0.125, abs=1e-12)  # 0.25 * 0.5, no observation
    # observed: (0.25 * 0.5) + 0.8 * 0.3 * (1 - 0.125)
    assert float(out.confidence[0]) == pytest.approx(0.125 + 0.24 * 0.875, abs=1e-12)


def test_movable_classes_and_buffer():
    conf = MODELS.build(dict(type='LaGSOpacityConfidence', num_classes=17))
    assert conf.is_dynamic_class.nonzero().flatten().tolist() == list(NUSCENES_MOVABLE_CLASSES)
    assert list(conf.state_dict()) == []  # non-persistent, as in the release
    waymo = LaGSOpacityConfidence(num_classes=15, movable_classes=WAYMO_MOVABLE_CLASSES)
    assert waymo.is_dynamic_class.nonzero().flatten().tolist() == [1, 2, 4, 8, 9]


@pytest.mark.parametrize(('manifest', 'num_classes'), [('sge-v99-nusc-f3p5', 17), ('sge-v99-waymo-f3p5', 15)])
def test_buffer_matches_the_official_manifest(manifest, num_classes):
    record = non_persistent(load_sge_manifest(manifest), 'confidence_tracker.is_dynamic_class')
    assert record['shape'] == [num_classes] and record['dtype'] == 'bool'
    movable = NUSCENES_MOVABLE_CLASSES if num_classes == 17 else WAYMO_MOVABLE_CLASSES
    buffer = LaGSOpacityConfidence(num_classes=num_classes, movable_classes=movable).is_dynamic_class
    assert list(buffer.shape) == record['shape'] and buffer.dtype == torch.bool


def test_bad_inputs_are_named():
    mem, in_fov = case_memory()
    conf = LaGSOpacityConfidence(num_classes=17)
    with pytest.raises(ValueError, match=r'in_fov must be a \(6,\) bool'):
        conf(mem, in_fov.float())
    with pytest.raises(ValueError, match=r'in_fov must be a \(6,\) bool'):
        conf(mem, in_fov[:3])
    with pytest.raises(ValueError, match='17 classes, the confidence expects 15'):
        LaGSOpacityConfidence(num_classes=15, movable_classes=(1,))(mem, in_fov)
    with pytest.raises(ValueError, match=r'movable_classes \[17\]'):
        LaGSOpacityConfidence(num_classes=17, movable_classes=(2, 17))
    with pytest.raises(ValueError, match='alpha must be in'):
        LaGSOpacityConfidence(num_classes=17, alpha=1.5)
    with pytest.raises(ValueError, match='depth_scale'):
        LaGSOpacityConfidence(num_classes=17, depth_scale=0.0)
