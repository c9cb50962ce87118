"""Data samples for the stages' ``loss(outputs, batch_data_samples)`` from batched test tensors."""

from __future__ import annotations

from mmdet3d.structures import Det3DDataSample
from torch import Tensor


def batch_samples(**fields: Tensor) -> list[Det3DDataSample]:
    """One ``Det3DDataSample`` per batch row, with ``fields[key][b]`` as its data field ``key``
    (e.g. ``gt_pano_sem`` / ``mask_camera`` (B, X, Y, Z), ``gt_depth`` (B, N, H, W))."""
    sizes = {key: len(value) for key, value in fields.items()}
    if len(set(sizes.values())) != 1:
        raise ValueError(f'batch_samples: the fields have different batch sizes {sizes}')
    samples = []
    for b in range(next(iter(sizes.values()))):
        sample = Det3DDataSample()
        for key, value in fields.items():
            sample.set_field(value[b], key)
        samples.append(sample)
    return samples
