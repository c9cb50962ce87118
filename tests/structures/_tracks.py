"""Small builders shared by the track-state, tracker and tracking-head tests: poses, detections, a
decoder stand-in."""

from __future__ import annotations

import math

import torch

from lags.structures import LaGSTrackInstances

OCC_RANGE = (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4)
LO = torch.tensor(OCC_RANGE[:3], dtype=torch.float64)
SIZE = torch.tensor(OCC_RANGE[3:], dtype=torch.float64) - LO
NUM_CLASSES = 3
EMBED = 8


def pose(yaw: float, translation: tuple[float, float, float]) -> torch.Tensor:
    """(4, 4) float64 frame2global with a rotation about z by ``yaw`` radians."""
    c, s = math.cos(yaw), math.sin(yaw)
    m = torch.eye(4, dtype=torch.float64)
    m[:2, :2] = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    m[:3, 3] = torch.tensor(translation, dtype=torch.float64)
    return m


def logits_for(scores) -> torch.Tensor:
    """(Q, K) logits whose max sigmoid is ``scores`` (class 0), other classes negligible."""
    s = torch.as_tensor(scores, dtype=torch.float64)
    logits = torch.full((len(s), NUM_CLASSES), -30.0, dtype=torch.float64)
    logits[:, 0] = torch.logit(s)
    return logits


def to01(centres: torch.Tensor) -> torch.Tensor:
    return (centres - LO) / SIZE


def detections(centres, scores, velocities=None, seed: int = 0) -> LaGSTrackInstances:
    """Fresh detections (ids -1) with 4 x 2 x 1.5 m boxes at ``centres`` (N, 3) metres."""
    centres = torch.as_tensor(centres, dtype=torch.float64).reshape(-1, 3)
    n = len(centres)
    boxes = torch.zeros(n, 9, dtype=torch.float64)
    boxes[:, :3] = centres
    boxes[:, 3:6] = torch.tensor([4.0, 2.0, 1.5], dtype=torch.float64)
    if velocities is not None:
        boxes[:, 7:9] = torch.as_tensor(velocities, dtype=torch.float64).reshape(-1, 2)
    gen = torch.Generator().manual_seed(seed)
    query = torch.randn(n, EMBED, generator=gen, dtype=torch.float64)
    inst = LaGSTrackInstances.from_detections(query, to01(centres), boxes, logits_for(scores))
    return inst.replace(scores=torch.as_tensor(scores, dtype=torch.float64).reshape(-1))


def redetect(tracks: LaGSTrackInstances, centres, scores) -> LaGSTrackInstances:
    """What a decoder would return for the propagated tracks: new centres and scores, same rows."""
    centres = torch.as_tensor(centres, dtype=torch.float64).reshape(-1, 3)
    boxes = tracks.boxes.clone()
    boxes[:, :3] = centres
    return tracks.replace(
        boxes=boxes,
        ref_points=to01(centres),
        cls_logits=logits_for(scores),
        scores=torch.as_tensor(scores, dtype=torch.float64).reshape(-1),
    )
