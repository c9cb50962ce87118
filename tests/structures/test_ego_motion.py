"""Ego-motion compensation helpers: hand-computed transforms and world-frame invariants (the
tracker's use of them: tests/models/trackers/test_runtime_tracker.py)."""

from __future__ import annotations

import math

import pytest
import torch

from lags.structures import relative_pose, transform_points
from tests.structures._tracks import pose


def test_relative_pose_hand_computed():
    # Previous frame = global; current frame 1 m ahead along x and turned left by 90 degrees.
    prev2global = pose(0.0, (0.0, 0.0, 0.0))
    cur2global = pose(math.pi / 2, (1.0, 0.0, 0.0))
    rel = relative_pose(prev2global, cur2global)
    pts = torch.tensor([[1.0, 0.0, 0.0], [2.0, 0.0, 0.5], [1.0, 3.0, 0.0]], dtype=torch.float64)
    # In the new frame x points along global +y and y along global -x.
    expected = torch.tensor([[0.0, 0.0, 0.0], [0.0, -1.0, 0.5], [3.0, 0.0, 0.0]], dtype=torch.float64)
    torch.testing.assert_close(transform_points(pts, rel), expected)


def test_static_world_point_stays_the_same_world_point():
    prev2global = pose(0.5236, (10.0, -5.0, 1.0))
    cur2global = pose(-0.7854, (12.5, -3.0, 0.4))
    world = torch.tensor([[20.0, 4.0, 0.7], [-3.0, 8.0, 2.0]], dtype=torch.float64)
    in_prev = transform_points(world, torch.linalg.inv(prev2global))
    in_cur = transform_points(in_prev, relative_pose(prev2global, cur2global))
    torch.testing.assert_close(transform_points(in_cur, cur2global), world)
    # The point did move in ego coordinates (the test is not trivially satisfied).
    assert (in_cur - in_prev).abs().max() > 1.0


def test_float32_points_keep_their_dtype_under_a_float64_pose():
    rel = relative_pose(pose(0.1, (600.0, 1600.0, 0.0)), pose(0.2, (602.0, 1601.0, 0.0)))
    assert rel.dtype == torch.float64
    out = transform_points(torch.ones(4, 3), rel)
    assert out.dtype == torch.float32 and torch.isfinite(out).all()


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match='prev2global'):
        relative_pose(torch.eye(3), torch.eye(4))
    with pytest.raises(ValueError, match='points'):
        transform_points(torch.zeros(2, 2), torch.eye(4))
    with pytest.raises(ValueError, match='non-finite'):
        relative_pose(torch.full((4, 4), float('nan')), torch.eye(4))
