"""Depth-bin layouts shared by the LSS lifting and its LiDAR depth supervision.

A layout is ``num_bins`` half-open intervals ``[edges[k], edges[k + 1])`` over
``[depth_min, depth_max)`` metres along the camera's optical axis (the camera-frame ``z``, not the
ray length). The depth loss labels a LiDAR depth ``d`` with the bin whose interval contains it. The
lifting places bin ``k``'s pseudo point at :func:`lifting_depths`: the bin **start** ``edges[k]``
(``anchor='start'``, the release: ``1 + k * 44 / 92`` for the paper's bins, 1.0 ... 44.52 m; 45 m
is never reached) or, as an option, the bin centre ``(edges[k] + edges[k + 1]) / 2``
(``anchor='centre'``, the point of the interval nearest to every return it labels).

Layouts:

* ``'uniform'`` (the paper's default): equal widths ``(depth_max - depth_min) / num_bins``;
  92 bins over [1, 45] m are 0.478 m wide.
* ``'lid'``: linear-increasing discretisation (CaDDN, Reading et al. 2021): the width of bin ``k``
  grows linearly with ``k``, i.e. ``edges[k] = depth_min + (depth_max - depth_min) * k (k + 1) /
  (num_bins (num_bins + 1))``, finer near the camera where pixels cover less ground.
"""

import torch
from torch import Tensor

DEPTH_BIN_MODES = ('uniform', 'lid')
#: Where in its bin the lifting puts a pseudo point: the release's bin start, or the bin centre.
DEPTH_BIN_ANCHORS = ('start', 'centre')


def check_depth_bins(depth_min: float, depth_max: float, num_bins: int, mode: str) -> None:
    """Raise ``ValueError`` naming the argument at fault if the layout is not valid.

    ``depth_min`` must be positive: bins at or behind the camera centre cannot be lifted.
    """
    if mode not in DEPTH_BIN_MODES:
        raise ValueError(f'depth bin mode {mode!r} is unknown; allowed: {DEPTH_BIN_MODES}')
    if not depth_min > 0:
        raise ValueError(f'depth_min must be > 0 (points at or behind the camera), got {depth_min}')
    if not depth_max > depth_min:
        raise ValueError(f'depth_max ({depth_max}) must be larger than depth_min ({depth_min})')
    if int(num_bins) != num_bins or num_bins < 1:
        raise ValueError(f'num_bins must be a positive integer, got {num_bins}')


def depth_bin_edges(
    depth_min: float = 1.0, depth_max: float = 45.0, num_bins: int = 92, mode: str = 'uniform'
) -> Tensor:
    """Bin edges in metres, float64 tensor of shape ``(num_bins + 1,)``, increasing."""
    check_depth_bins(depth_min, depth_max, num_bins, mode)
    k = torch.arange(num_bins + 1, dtype=torch.float64, device='cpu')  # also under torch.device('meta')
    if mode == 'uniform':
        frac = k / num_bins
    else:  # 'lid'
        frac = k * (k + 1) / (num_bins * (num_bins + 1))
    return depth_min + (depth_max - depth_min) * frac


def depth_bin_centres(
    depth_min: float = 1.0, depth_max: float = 45.0, num_bins: int = 92, mode: str = 'uniform'
) -> Tensor:
    """Bin centres in metres, float64 tensor of shape ``(num_bins,)`` (the lifting's
    ``anchor='centre'`` option)."""
    edges = depth_bin_edges(depth_min, depth_max, num_bins, mode)
    return 0.5 * (edges[:-1] + edges[1:])


def lifting_depths(
    depth_min: float = 1.0,
    depth_max: float = 45.0,
    num_bins: int = 92,
    mode: str = 'uniform',
    anchor: str = 'start',
) -> Tensor:
    """Camera-``z`` depth (metres) of the pseudo point of every bin, float32 ``(num_bins,)``.

    float32 as the release builds its frustum grids, whatever the model's dtype. ``anchor='start'``
    with the uniform layout computes ``depth_min + k * step`` in float32 with ``step = (depth_max -
    depth_min) / num_bins`` rounded to float32 once (the release's values bit for bit); every other
    combination is the float64 value of :func:`depth_bin_edges` / :func:`depth_bin_centres` rounded
    to float32.
    """
    if anchor not in DEPTH_BIN_ANCHORS:
        raise ValueError(f'depth bin anchor {anchor!r} is unknown; allowed: {DEPTH_BIN_ANCHORS}')
    check_depth_bins(depth_min, depth_max, num_bins, mode)
    if anchor == 'start' and mode == 'uniform':
        f32 = dict(dtype=torch.float32, device='cpu')
        step = torch.tensor((depth_max - depth_min) / num_bins, **f32)
        return torch.arange(num_bins, **f32) * step + torch.tensor(depth_min, **f32)
    if anchor == 'start':
        return depth_bin_edges(depth_min, depth_max, num_bins, mode)[:-1].float()
    return depth_bin_centres(depth_min, depth_max, num_bins, mode).float()


def depth_to_bin(depth: Tensor, edges: Tensor) -> Tensor:
    """Bin index of each depth (any shape, metres) -> int64 of the same shape, -1 outside the range.

    A depth ``d`` goes to the ``k`` with ``edges[k] <= d < edges[k + 1]``; ``d < edges[0]``,
    ``d >= edges[-1]`` and non-finite values get -1.
    """
    edges = edges.to(device=depth.device, dtype=torch.float64)
    d = depth.to(torch.float64)
    idx = torch.bucketize(d, edges, right=True) - 1
    valid = torch.isfinite(d) & (d >= edges[0]) & (d < edges[-1])
    return torch.where(valid, idx, torch.full_like(idx, -1))
