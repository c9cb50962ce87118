"""LaGSFPN: released sizes, level selection, top-down path, config errors."""

import pytest
import torch
import torch.nn.functional as F
from mmdet3d.registry import MODELS

import lags  # noqa: F401  (registration)


def _count(model) -> int:
    return sum(p.numel() for p in model.parameters())


def test_released_sizes_and_shapes():
    v99 = MODELS.build(dict(type='LaGSFPN', in_channels=[768, 1024], num_outs=1))
    r50 = MODELS.build(dict(type='LaGSFPN', in_channels=[256, 512, 1024, 2048], num_outs=4))
    assert _count(v99) == 1_049_344 and _count(r50) == 3_344_384
    out = v99([torch.randn(1, 768, 5, 7), torch.randn(1, 1024, 3, 4)])
    assert isinstance(out, tuple) and [o.shape for o in out] == [(1, 256, 5, 7)]


def test_one_level_is_a_lateral_and_an_output_conv_without_dead_parameters():
    """The smoke model's neck (one backbone level in, one out): output_conv(lateral_conv(x)), and every
    parameter gets a gradient from the single output."""
    torch.manual_seed(0)
    neck = MODELS.build(dict(type='LaGSFPN', in_channels=[6], out_channels=4, num_outs=1))
    x = torch.randn(2, 6, 5, 7)
    (out,) = neck([x])
    torch.testing.assert_close(out, neck.output_convs[0](neck.lateral_convs[0](x)))
    out.sum().backward()
    assert all(p.grad is not None for p in neck.parameters())
    assert _count(neck) == (6 * 4 + 4) + (4 * 4 * 9 + 4)


def test_out_levels_drop_finer_inputs_and_follow_the_top_down_sum():
    torch.manual_seed(0)
    neck = MODELS.build(
        dict(type='LaGSFPN', in_channels=[2, 3, 4], out_channels=5, out_levels=[1, 2])
    ).double()
    assert len(neck.lateral_convs) == 2 and len(neck.output_convs) == 2
    inputs = [torch.randn(1, c, 8 // 2**i, 6 // 2**i, dtype=torch.float64) for i, c in enumerate([2, 3, 4])]
    out = neck(inputs)
    top = neck.lateral_convs[1](inputs[2])
    mid = neck.lateral_convs[0](inputs[1]) + F.interpolate(top, size=inputs[1].shape[-2:], mode='nearest')
    torch.testing.assert_close(out[0], neck.output_convs[0](mid))
    torch.testing.assert_close(out[1], neck.output_convs[1](top))


def test_config_errors():
    with pytest.raises(ValueError, match='exactly one'):
        MODELS.build(dict(type='LaGSFPN', in_channels=[4, 8]))
    with pytest.raises(ValueError, match='exactly one'):
        MODELS.build(dict(type='LaGSFPN', in_channels=[4, 8], num_outs=1, out_levels=[0]))
    with pytest.raises(ValueError, match='sorted, unique'):
        MODELS.build(dict(type='LaGSFPN', in_channels=[4, 8], out_levels=[1, 0]))
    with pytest.raises(ValueError, match='within 0..1'):
        MODELS.build(dict(type='LaGSFPN', in_channels=[4, 8], num_outs=3))
    neck = MODELS.build(dict(type='LaGSFPN', in_channels=[4, 8], num_outs=1))
    with pytest.raises(ValueError, match='expects 2 inputs'):
        neck([torch.randn(1, 4, 4, 4)])


def test_init_is_xavier_with_zero_bias():
    neck = MODELS.build(dict(type='LaGSFPN', in_channels=[4, 8], out_channels=6, num_outs=2))
    for conv in neck.lateral_convs:
        conv.bias.data.fill_(1.0)
    neck.init_weights()
    for conv in [*neck.lateral_convs, *neck.output_convs]:
        assert torch.count_nonzero(conv.bias) == 0
