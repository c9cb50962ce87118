"""Reading a data sample's metainfo and GT boxes: the one home of these helpers.

The pipeline writes what the model reads (``LaGSLoadMultiViewImages``, ``LaGSGridFrame``,
``LaGSPackOccInputs``): camera matrices in the grid frame, the grid pose ``grid2global``, the frame's
``timestamp`` and the data's ``sequence_start`` flag. A missing key raises a ``KeyError`` that names it
and the transform that writes it.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from mmdet3d.structures import Det3DDataSample
from torch import Tensor

#: Where each metainfo key the models read comes from (named in the errors).
_WRITTEN_BY = (
    'LaGSLoadMultiViewImages, LaGSGridFrame, LaGSPackOccInputs meta_keys; tracking also needs '
    "'ego2global', 'timestamp' and 'sequence_start'"
)


def meta(sample: Det3DDataSample, key: str, index: int = 0):
    """One metainfo entry of a data sample (``index``: its place in the batch, for the error)."""
    if key not in sample.metainfo:
        raise KeyError(
            f'data sample {index} has no metainfo {key!r} (has {sorted(sample.metainfo)}); the pipeline '
            f'must load it ({_WRITTEN_BY})'
        )
    return sample.metainfo[key]


def stack_meta(samples: Sequence[Det3DDataSample], key: str, device: torch.device) -> Tensor:
    """(B, ...) float32 tensor of one per-sample metainfo matrix (e.g. ``grid2img`` (N, 4, 4))."""
    values = [
        torch.as_tensor(np.asarray(meta(sample, key, i)), dtype=torch.float32)
        for i, sample in enumerate(samples)
    ]
    return torch.stack(values).to(device)


def stack_field(
    samples: Sequence[Det3DDataSample], key: str, device: torch.device, written_by: str
) -> Tensor:
    """(B, ...) tensor of one per-sample data field (e.g. ``gt_depth`` (N, H, W)), on ``device``.

    Raises:
        KeyError: a sample lacks ``key``; the message names the sample and ``written_by`` (the
            transform that loads it).
    """
    for i, sample in enumerate(samples):
        if key not in sample:
            raise KeyError(f'data sample {i} has no {key!r}; load it with {written_by}')
    return torch.stack([torch.as_tensor(getattr(s, key)) for s in samples]).to(device)


def grid_pose(sample: Det3DDataSample) -> Tensor:
    """(4, 4) float64 pose of the sample's grid frame in the global frame (``grid2global``, written
    by ``LaGSGridFrame``)."""
    if 'grid2global' not in sample.metainfo:
        raise KeyError(
            "data sample has no metainfo 'grid2global': add LaGSGridFrame to the pipeline before "
            "LaGSPackOccInputs (it needs 'ego2global' and 'lidar2ego')"
        )
    return torch.as_tensor(np.asarray(sample.metainfo['grid2global']), dtype=torch.float64)


def timestamp(sample: Det3DDataSample) -> float:
    """The frame's time in seconds (metainfo ``timestamp``)."""
    return float(meta(sample, 'timestamp'))


def sequence_start(sample: Det3DDataSample) -> bool:
    """The data's flag that this frame opens a new sequence (metainfo ``sequence_start``)."""
    return bool(meta(sample, 'sequence_start'))


def gravity_centre_boxes(boxes) -> Tensor:
    """(M, 9) [x, y, z (gravity centre), l, w, h, yaw, vx, vy] from a Tensor or mmdet3d boxes.

    mmdet3d's ``BaseInstance3DBoxes`` store the bottom centre; a plain (M, 9) tensor is taken as
    gravity-centred already.
    """
    if hasattr(boxes, 'gravity_center'):
        t = boxes.tensor
        if t.shape[1] < 9:
            raise ValueError(f'gt_bboxes_3d needs velocity (box_dim 9), got box_dim {t.shape[1]}')
        return torch.cat([boxes.gravity_center, t[:, 3:9]], dim=1)
    return boxes


def grid_boxes(sample: Det3DDataSample) -> Tensor:
    """(M, 9) GT boxes of a sample in the grid frame (see :func:`gravity_centre_boxes`)."""
    return gravity_centre_boxes(sample.gt_instances_3d.bboxes_3d)
