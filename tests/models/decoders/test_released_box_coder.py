"""The released box code (``lags.models.task_modules.released_box_coder``): layout, round trip,
the reference-point refinement over the box range."""

from __future__ import annotations

import math

import pytest
import torch

from lags.models.task_modules import (
    RELEASED_CENTRE_DIMS,
    ReleasedBoxCoder,
    boxes_to_released_code,
    encode_boxes_3d,
    released_code_to_box_code,
    released_code_to_boxes,
)

BOX_RANGE = (-51.2, -51.2, -1.0, 51.2, 51.2, 5.4)


def test_released_box_code_round_trip_and_loss_invariance():
    g = torch.Generator().manual_seed(1)
    boxes = torch.cat(
        [
            torch.randn(6, 3, generator=g, dtype=torch.float64) * 10,
            torch.rand(6, 3, generator=g, dtype=torch.float64) * 4 + 0.5,
            (torch.rand(6, 1, generator=g, dtype=torch.float64) * 2 - 1) * math.pi * 0.99,
            torch.randn(6, 2, generator=g, dtype=torch.float64),
        ],
        1,
    )
    code = boxes_to_released_code(boxes)
    assert code.shape == (6, 10)
    torch.testing.assert_close(code[:, [0, 1, 4]], boxes[:, :3])
    torch.testing.assert_close(code[:, 2].exp(), boxes[:, 4])  # width first
    torch.testing.assert_close(released_code_to_boxes(code), boxes)
    # the L1 over our code equals the L1 over the released code (a permutation up to sin/cos signs)
    other = boxes.flip(0)
    ours = (encode_boxes_3d(boxes) - encode_boxes_3d(other)).abs().sum()
    released = (boxes_to_released_code(boxes) - boxes_to_released_code(other)).abs().sum()
    torch.testing.assert_close(ours, released)
    with pytest.raises(ValueError, match='10 values'):
        released_code_to_boxes(code[:, :9])


def test_released_code_to_box_code_is_a_permutation():
    code = torch.arange(10.0)[None]
    assert released_code_to_box_code(code).tolist() == [[0.0, 1.0, 4.0, 3.0, 2.0, 5.0, 6.0, 7.0, 8.0, 9.0]]
    with pytest.raises(ValueError, match='10 values'):
        released_code_to_box_code(code[:, :9])


@pytest.mark.parametrize('dtype', [torch.float64, torch.float32])
def test_refine_centre_moves_the_reference_in_logit_space(dtype):
    coder = ReleasedBoxCoder(BOX_RANGE)
    g = torch.Generator().manual_seed(0)
    code = torch.randn(2, 4, 10, generator=g).to(dtype)
    ref01 = torch.rand(4, 3, generator=g).to(dtype)
    refined, centre01 = coder.refine_centre(code, ref01)
    dims = list(RELEASED_CENTRE_DIMS)
    expected01 = (code[..., dims] + torch.logit(ref01.clamp(1e-5, 1 - 1e-5))).sigmoid()
    torch.testing.assert_close(centre01, expected01)
    torch.testing.assert_close(refined[..., dims], coder.denormalise(expected01))
    others = [i for i in range(10) if i not in dims]
    assert torch.equal(refined[..., others], code[..., others])
    torch.testing.assert_close(coder.normalise(coder.denormalise(ref01)), ref01)
    lo, size = coder.bounds(ref01)
    assert lo.dtype == dtype and lo.tolist() == pytest.approx([-51.2, -51.2, -1.0])
    assert size.tolist() == pytest.approx([102.4, 102.4, 6.4])


def test_box_range_is_checked():
    with pytest.raises(ValueError, match='box_range'):
        ReleasedBoxCoder((0.0, 0.0, 0.0, 1.0, 1.0))
    with pytest.raises(ValueError, match='box_range'):
        ReleasedBoxCoder((1.0, 0.0, 0.0, 0.0, 1.0, 1.0))
