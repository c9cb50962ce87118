"""SGE's temporal Gaussian memory: shape checks, selection, concatenation, detaching, casting."""

from __future__ import annotations

import pytest
import torch

from lags.structures import NO_INSTANCE_ID, LaGSGaussianMemory

EMBED, CLASSES = 6, 5


def make(num: int, dtype: torch.dtype = torch.float32, offset: float = 0.0) -> LaGSGaussianMemory:
    """A memory whose means[:, 0] = offset + 0 .. num-1 (to follow rows through operations)."""
    means = torch.zeros(num, 3, dtype=dtype)
    means[:, 0] = offset + torch.arange(num, dtype=dtype)
    rot = torch.zeros(num, 4, dtype=dtype)
    rot[:, 0] = 1.0
    return LaGSGaussianMemory.fresh(
        query=torch.randn(num, EMBED, dtype=dtype),
        means=means,
        scales=torch.full((num, 3), 0.5, dtype=dtype),
        rotations=rot,
        opacities=torch.linspace(0.0, 1.0, num, dtype=dtype),
        logits=torch.randn(num, CLASSES, dtype=dtype),
    )


def test_fresh_state_and_sizes():
    mem = make(4)
    assert len(mem) == 4 and mem.embed_dims == EMBED and mem.num_classes == CLASSES
    assert mem.age.dtype == torch.int64 and mem.ids.dtype == torch.int64
    assert torch.equal(mem.age, torch.zeros(4, dtype=torch.int64))
    assert torch.equal(mem.confidence, torch.zeros(4))
    assert torch.equal(mem.ids, torch.full((4,), NO_INSTANCE_ID))
    assert list(mem.fields()) == [
        'query', 'means', 'scales', 'rotations', 'opacities', 'logits', 'age', 'confidence', 'ids'
    ]  # fmt: skip


def test_empty():
    mem = LaGSGaussianMemory.empty(EMBED, CLASSES, dtype=torch.float64)
    assert len(mem) == 0
    assert mem.query.shape == (0, EMBED) and mem.logits.shape == (0, CLASSES)
    assert mem.dtype == torch.float64 and mem.age.dtype == torch.int64


@pytest.mark.parametrize(
    ('field', 'value', 'message'),
    [
        ('means', torch.zeros(3, 2), 'means must have shape (3, 3)'),
        ('rotations', torch.zeros(3, 3), 'rotations must have shape (3, 4)'),
        ('opacities', torch.zeros(4), 'opacities must have shape (3,)'),
        ('logits', torch.zeros(3), 'logits must have shape'),
        ('age', torch.zeros(3), 'age must be int64'),
        ('ids', torch.zeros(3, dtype=torch.int32), 'ids must be int64'),
        ('confidence', torch.zeros(3, dtype=torch.int64), 'confidence must be floating point'),
    ],
)
def test_bad_field_is_named(field, value, message):
    fields = make(3).fields()
    fields[field] = value
    with pytest.raises(ValueError, match=message.replace('(', r'\(').replace(')', r'\)')):
        LaGSGaussianMemory(**fields)


def test_non_tensor_field():
    fields = make(2).fields()
    fields['query'] = [[0.0] * EMBED] * 2
    with pytest.raises(TypeError, match='query must be a Tensor'):
        LaGSGaussianMemory(**fields)


def test_index_by_mask_indices_and_slice():
    mem = make(5)
    by_mask = mem.index(torch.tensor([True, False, True, False, True]))
    assert by_mask.means[:, 0].tolist() == [0.0, 2.0, 4.0]
    assert torch.equal(by_mask.query, mem.query[[0, 2, 4]])
    by_idx = mem.index(torch.tensor([3, 0]))  # order kept
    assert by_idx.means[:, 0].tolist() == [3.0, 0.0]
    assert mem.index([1, 1]).means[:, 0].tolist() == [1.0, 1.0]
    assert mem.index(slice(1, 3)).means[:, 0].tolist() == [1.0, 2.0]
    with pytest.raises(IndexError, match=r'bool selection must have shape \(5,\)'):
        mem.index(torch.tensor([True, False]))
    with pytest.raises(IndexError, match='1-D integer'):
        mem.index(torch.tensor([[0, 1]]))


def test_cat_keeps_order_and_checks_sizes():
    a, b = make(2), make(3, offset=10.0)
    both = LaGSGaussianMemory.cat([a, b])
    assert len(both) == 5
    assert both.means[:, 0].tolist() == [0.0, 1.0, 10.0, 11.0, 12.0]
    assert torch.equal(both.query, torch.cat([a.query, b.query]))
    assert len(LaGSGaussianMemory.cat([a, LaGSGaussianMemory.empty(EMBED, CLASSES)])) == 2
    with pytest.raises(ValueError, match=r'memory 1 has \(C, K\) = \(6, 4\)'):
        LaGSGaussianMemory.cat([a, LaGSGaussianMemory.empty(EMBED, CLASSES - 1)])
    with pytest.raises(ValueError, match='at least one'):
        LaGSGaussianMemory.cat([])


def test_detach_replace_and_to():
    mem = make(3)
    q = mem.query.clone().requires_grad_(True)
    live = mem.replace(query=q * 2.0)
    assert live.query.requires_grad and not live.detach().query.requires_grad
    with pytest.raises(KeyError, match='no field'):
        mem.replace(centers=mem.means)
    with pytest.raises(ValueError, match='means must have shape'):  # P now disagrees
        mem.replace(query=torch.zeros(2, EMBED))
    with pytest.raises(ValueError, match='query must have shape'):
        mem.replace(query=torch.zeros(3))
    wide = mem.to(dtype=torch.float64)
    assert wide.means.dtype == torch.float64 and wide.confidence.dtype == torch.float64
    assert wide.age.dtype == torch.int64 and wide.ids.dtype == torch.int64
    assert torch.equal(wide.means.float(), mem.means)
    assert mem.to('cpu').device.type == 'cpu'
