"""LaGSGaussianFoVLoss: SGE's opacity penalty on fresh Gaussians outside every camera's FoV."""

from __future__ import annotations

import pytest
import torch
from mmdet3d.registry import MODELS

from lags.models.losses import LaGSGaussianFoVLoss


def test_hand_case_and_gradient():
    opac = torch.tensor([0.2, 0.9, 0.5, 0.4], requires_grad=True)
    in_fov = torch.tensor([True, False, True, False])
    loss = LaGSGaussianFoVLoss()
    out = loss(opac, in_fov)
    # 0.1 * (0.9 + 0.4) / 4: in-FoV Gaussians add 0 but count in the mean
    assert float(out.detach()) == pytest.approx(0.1 * 1.3 / 4, rel=1e-6)
    out.backward()
    torch.testing.assert_close(opac.grad, torch.tensor([0.0, 0.025, 0.0, 0.025]))


def test_all_inside_and_empty_give_zero():
    loss = LaGSGaussianFoVLoss(loss_weight=0.5)
    assert float(loss(torch.rand(5), torch.ones(5, dtype=torch.bool))) == 0.0
    opac = torch.zeros(0, requires_grad=True)
    out = loss(opac, torch.zeros(0, dtype=torch.bool))
    assert float(out.detach()) == 0.0
    out.backward()
    assert opac.grad is not None


def test_registry_default_and_bad_inputs():
    loss = MODELS.build(dict(type='LaGSGaussianFoVLoss'))
    assert loss.loss_weight == 0.1
    with pytest.raises(ValueError, match='in_fov must have the shape'):
        loss(torch.rand(4), torch.ones(3, dtype=torch.bool))
    with pytest.raises(ValueError, match='bool'):
        loss(torch.rand(4), torch.ones(4))
