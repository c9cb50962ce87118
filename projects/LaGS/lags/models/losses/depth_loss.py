"""LiDAR depth supervision of the LSS depth distribution (paper Sec. III-E, following COTR)."""

import torch
import torch.nn.functional as F
from mmdet3d.registry import MODELS
from torch import Tensor, nn

from ..view_transformers.depth_bins import check_depth_bins, depth_bin_edges, depth_to_bin


@MODELS.register_module()
class LaGSDepthLoss(nn.Module):
    """Binary cross-entropy between the predicted depth distribution and one-hot LiDAR bins.

    Target: the sparse LiDAR depth map ``gt_depth (B, N, H, W)`` (metres along the camera
    ``z`` axis at the augmented image resolution, 0 where there is no return) is reduced to the
    feature grid ``(h, w) = (H, W) / downsample`` by taking, per feature cell, the *minimum* over
    its valid returns (the closest surface, which occludes the rest). A cell is valid when it has a
    return and that depth lies in ``[depth_min, depth_max)``; its target is the one-hot vector of
    the bin containing the depth (same bin layout as the lifting, ``depth_bins.py``).

    Loss: ``loss_weight * sum_{valid cells} sum_k BCE(p_k, y_k) / max(1, #valid cells)``, i.e. the
    per-cell BCE summed over the bins, averaged over valid cells; invalid cells contribute nothing.
    Computed in float32 outside autocast. With no valid cell the loss is an exact 0 that still
    carries a (zero) gradient.

    Zero for a perfect prediction: when ``p`` equals the one-hot target on every valid cell,
    every term is ``-1 * log 1`` or ``-(1 - 0) log(1 - 0)``, so the loss is exactly 0 (BCE against
    a one-hot target has no entropy floor); any other distribution gives a positive loss.

    Args:
        downsample: stride between ``gt_depth`` pixels and feature cells (16).
        depth_min / depth_max / num_bins / bin_mode: the bin layout (1 m, 45 m, 92, 'uniform').
        loss_weight: weight of the loss (1.0).
    """

    def __init__(
        self,
        downsample: int = 16,
        depth_min: float = 1.0,
        depth_max: float = 45.0,
        num_bins: int = 92,
        bin_mode: str = 'uniform',
        loss_weight: float = 1.0,
    ) -> None:
        super().__init__()
        check_depth_bins(depth_min, depth_max, num_bins, bin_mode)
        if int(downsample) != downsample or downsample < 1:
            raise ValueError(f'LaGSDepthLoss: downsample must be a positive int, got {downsample}')
        self.downsample = int(downsample)
        self.num_bins = num_bins
        self.loss_weight = float(loss_weight)
        # Plain float64 attribute (not a buffer): bin edges must not be rounded by model.half().
        self.edges = depth_bin_edges(depth_min, depth_max, num_bins, bin_mode)

    def cell_targets(self, gt_depth: Tensor) -> tuple[Tensor, Tensor]:
        """Min-pooled LiDAR depth per feature cell and its bin.

        Args:
            gt_depth: ``(B, N, H, W)`` metres, 0 (or negative / non-finite) = no return.

        Returns:
            ``cell_depth``: ``(B, N, h, w)`` float32, the closest return per cell (``inf`` if none);
            ``cell_bin``: ``(B, N, h, w)`` int64 bin index, -1 for invalid cells.
        """
        if gt_depth.dim() != 4:
            raise ValueError(f'gt_depth must have shape (B, N, H, W), got {tuple(gt_depth.shape)}')
        bsz, ncam, height, width = gt_depth.shape
        s = self.downsample
        if height % s or width % s:
            raise ValueError(f'gt_depth size {height}x{width} is not a multiple of downsample={s}')
        d = gt_depth.float()
        d = torch.where(torch.isfinite(d) & (d > 0), d, torch.full_like(d, float('inf')))
        cells = d.view(bsz, ncam, height // s, s, width // s, s)
        cell_depth = cells.amin(dim=(3, 5))
        return cell_depth, depth_to_bin(cell_depth, self.edges)

    def forward(self, depth: Tensor, gt_depth: Tensor) -> Tensor:
        """Args:
            depth: ``(B, N, D, h, w)`` predicted probabilities over the ``D`` bins.
            gt_depth: ``(B, N, h * downsample, w * downsample)`` sparse LiDAR depth in metres.

        Returns:
            Scalar loss (float32).
        """
        if depth.dim() != 5 or depth.shape[2] != self.num_bins:
            raise ValueError(f'depth must have shape (B, N, {self.num_bins}, h, w), got {tuple(depth.shape)}')
        bsz, ncam, _, h, w = depth.shape
        expected = (bsz, ncam, h * self.downsample, w * self.downsample)
        if tuple(gt_depth.shape) != expected:
            raise ValueError(
                f'gt_depth has shape {tuple(gt_depth.shape)}; for depth {tuple(depth.shape)} and '
                f'downsample={self.downsample} it must be {expected}'
            )
        _, cell_bin = self.cell_targets(gt_depth)
        valid = cell_bin >= 0  # (B, N, h, w)
        with torch.autocast(device_type=depth.device.type, enabled=False):
            pred = depth.float().permute(0, 1, 3, 4, 2)[valid]  # (V, D)
            target = F.one_hot(cell_bin[valid], self.num_bins).to(pred.dtype)
            bce = F.binary_cross_entropy(pred, target, reduction='sum')
            return self.loss_weight * bce / max(1, int(valid.sum()))
