"""Depth-bin layouts: edges, centres, the lifting's bin depths and bin lookup."""

import pytest
import torch

from lags.models.view_transformers import depth_bin_centres, depth_bin_edges, depth_to_bin, lifting_depths


def test_uniform_paper_bins():
    edges = depth_bin_edges(1.0, 45.0, 92, 'uniform')
    assert edges.shape == (93,) and edges.dtype == torch.float64
    assert float(edges[0]) == 1.0 and float(edges[-1]) == 45.0
    torch.testing.assert_close(edges[1:] - edges[:-1], torch.full((92,), 44.0 / 92, dtype=torch.float64))
    centres = depth_bin_centres(1.0, 45.0, 92)
    assert float(centres[0]) == pytest.approx(1.0 + 22.0 / 92)
    assert float(centres[-1]) == pytest.approx(45.0 - 22.0 / 92)


def test_lifting_depths_are_the_bin_starts_in_float32():
    """The release lifts bin k at its start 1 + k * 44 / 92 (float32: k * float32(44 / 92) + 1),
    not at its centre; 45 m is never reached."""
    starts = lifting_depths(1.0, 45.0, 92)
    assert starts.dtype == torch.float32 and starts.shape == (92,)
    expected = torch.arange(92, dtype=torch.float32) * torch.tensor(44.0 / 92, dtype=torch.float32) + 1.0
    assert torch.equal(starts, expected)
    assert float(starts[0]) == 1.0 and float(starts[-1]) == pytest.approx(45.0 - 44.0 / 92)
    torch.testing.assert_close(starts.double(), depth_bin_edges(1.0, 45.0, 92)[:-1], rtol=0, atol=1e-5)
    centres = lifting_depths(1.0, 45.0, 92, anchor='centre')
    half_bin = torch.full((92,), 22.0 / 92, dtype=torch.float64)
    torch.testing.assert_close(centres.double() - starts.double(), half_bin, rtol=0, atol=1e-5)
    lid = lifting_depths(1.0, 45.0, 4, 'lid')
    assert torch.equal(lid, torch.tensor([1.0, 5.4, 14.2, 27.4]))
    with pytest.raises(ValueError, match='anchor'):
        lifting_depths(anchor='end')


def test_lid_widths_grow_linearly():
    edges = depth_bin_edges(1.0, 45.0, 4, 'lid')
    # widths proportional to 1, 2, 3, 4 over 44 m: 4.4, 8.8, 13.2, 17.6
    torch.testing.assert_close(edges, torch.tensor([1.0, 5.4, 14.2, 27.4, 45.0], dtype=torch.float64))


def test_depth_to_bin_half_open_and_invalid():
    edges = depth_bin_edges(1.0, 5.0, 4)  # 1, 2, 3, 4, 5
    d = torch.tensor([[1.0, 1.999, 2.0, 4.999], [5.0, 0.5, float('inf'), float('nan')]])
    expected = torch.tensor([[0, 0, 1, 3], [-1, -1, -1, -1]])
    assert torch.equal(depth_to_bin(d, edges), expected)


@pytest.mark.parametrize(
    'args, match',
    [
        ((0.0, 45.0, 92, 'uniform'), 'depth_min'),
        ((5.0, 5.0, 92, 'uniform'), 'depth_max'),
        ((1.0, 45.0, 0, 'uniform'), 'num_bins'),
        ((1.0, 45.0, 92, 'log'), 'unknown'),
    ],
)
def test_bad_layouts_raise(args, match):
    with pytest.raises(ValueError, match=match):
        depth_bin_edges(*args)
