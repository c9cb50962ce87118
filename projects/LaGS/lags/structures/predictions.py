"""What ``LaGS.predict`` writes into a data sample besides the panoptic volumes.

- ``pred_track_instances`` (:func:`track_predictions`): the frame's tracks, one row per track, as
  mmdet's video models report them;
- ``pred_gaussians`` (:func:`gaussian_predictions`, on request): the encoder's Gaussians of one
  sample, one row per Gaussian, with the stream sizes and names as metainfo.

Everything is detached and on the CPU, as ``pred_pano_sem`` / ``pred_pano_inst`` are.
"""

from __future__ import annotations

from typing import Any

from mmengine.structures import InstanceData
from torch import Tensor

#: Per-Gaussian fields of the encoder's ``Gaussians`` copied into ``pred_gaussians``.
GAUSSIAN_FIELDS = ('means', 'scales', 'rotations', 'opacities', 'features', 'semantic_logits')


def _cpu(value: Tensor) -> Tensor:
    return value.detach().cpu()


def track_predictions(ids: Tensor, scores: Tensor, labels: Tensor, boxes: Tensor) -> InstanceData:
    """The tracks of a frame as ``InstanceData`` (K rows, the order of the tracker's report).

    Args:
        ids: (K,) positive track ids (the ids painted into ``pred_pano_inst``).
        scores: (K,) track / instance scores in [0, 1].
        labels: (K,) dataset class of each track (e.g. Occ3D ids, not logit indices).
        boxes: (K, 9) [x, y, z, l, w, h, yaw, vx, vy] metres / radians / m/s in the grid frame.

    Returns:
        ``InstanceData`` with ``ids`` / ``labels`` (K,) int64, ``scores`` (K,) and ``boxes`` (K, 9)
        in their own float dtype.
    """
    num = len(ids)
    boxes = boxes.reshape(num, -1) if boxes.numel() else boxes.new_zeros(num, 9)
    for name, value in (('scores', scores), ('labels', labels)):
        if value.shape != (num,):
            raise ValueError(f'track_predictions: {name} must be ({num},) like ids, got {tuple(value.shape)}')
    if boxes.shape[1] != 9:
        raise ValueError(f'track_predictions: boxes must be ({num}, 9), got {tuple(boxes.shape)}')
    return InstanceData(
        ids=_cpu(ids).long(), scores=_cpu(scores), labels=_cpu(labels).long(), boxes=_cpu(boxes)
    )


def gaussian_predictions(gaussians: Any, index: int) -> InstanceData:
    """Sample ``index`` of the encoder's ``Gaussians`` (fields (B, G, ...)) as ``InstanceData``.

    Returns:
        G rows: ``means`` (G, 3) m, ``scales`` (G, 3) m, ``rotations`` (G, 4) quaternions (w, x, y,
        z), ``opacities`` (G,), ``features`` (G, C), ``semantic_logits`` (G, K'); metainfo
        ``stream_sizes`` / ``stream_names`` (stream order, sizes summing to G).
    """
    fields = {name: _cpu(getattr(gaussians, name)[index]) for name in GAUSSIAN_FIELDS}
    meta = dict(stream_sizes=list(gaussians.stream_sizes), stream_names=list(gaussians.stream_names))
    return InstanceData(metainfo=meta, **fields)
