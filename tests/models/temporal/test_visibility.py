"""The camera field-of-view test against hand-projected points."""

from __future__ import annotations

import pytest
import torch
from mmdet3d.registry import MODELS

import lags.models  # noqa: F401  (registration)
from lags.models.temporal import LaGSCameraFoV, in_camera_fov

# A 100 x 80 pixel pinhole camera, focal 100 px, principal point (50, 40).
IMG_HW = (80, 100)
INTRINSICS = torch.tensor(
    [[100.0, 0.0, 50.0, 0.0], [0.0, 100.0, 40.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
    dtype=torch.float64,
)
# Grid: x forward, y left, z up. Camera axes: x right, y down, z along the view.
FRONT = torch.tensor(
    [[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
    dtype=torch.float64,
)
BACK = torch.tensor(
    [[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
    dtype=torch.float64,
)

# point -> (u, v, depth) in the front camera worked out by hand: u = 50 - 100 y / x, v = 40 - 100 z / x.
CASES = [
    ((10.0, 2.0, 1.0), True),  # u 30, v 30
    ((10.0, 6.0, 0.0), False),  # u -10: left of the image
    ((10.0, -4.9, 0.0), True),  # u 99
    ((10.0, -5.0, 0.0), False),  # u 100 = W: on the border, out (strict)
    ((10.0, 5.0, 0.0), False),  # u 0: on the border, out
    ((10.0, 0.0, 3.9), True),  # v 1
    ((10.0, 0.0, 4.0), False),  # v 0
    ((10.0, 0.0, -3.9), True),  # v 79
    ((-10.0, 0.0, 0.0), False),  # behind: depth -10, the naive division would give (50, 40)
    ((0.5, 0.0, 0.0), False),  # depth 0.5 m < min_depth
    ((1.0, 0.0, 0.0), False),  # depth = min_depth: out (strict)
    ((1.01, 0.0, 0.0), True),
]


def test_front_camera_hand_projected():
    means = torch.tensor([p for p, _ in CASES], dtype=torch.float64)
    got = in_camera_fov(means, (INTRINSICS @ FRONT)[None], IMG_HW)
    assert got.dtype == torch.bool
    assert got.tolist() == [v for _, v in CASES]


def test_any_camera_counts():
    means = torch.tensor([[10.0, 2.0, 1.0], [-10.0, 0.0, 0.0], [0.0, 30.0, 0.0]], dtype=torch.float32)
    grid2img = torch.stack([INTRINSICS @ FRONT, INTRINSICS @ BACK]).float()
    # front only, back only (u = 50 + 100 * 0 / 10), neither (beside the car, depth 0 in both).
    assert in_camera_fov(means, grid2img, IMG_HW).tolist() == [True, True, False]
    assert in_camera_fov(means, grid2img[:1], IMG_HW).tolist() == [True, False, False]


def test_min_depth_is_an_argument_and_module():
    means = torch.tensor([[3.0, 0.0, 0.0]])
    grid2img = (INTRINSICS @ FRONT)[None].float()
    assert in_camera_fov(means, grid2img, IMG_HW, min_depth=1.0).tolist() == [True]
    assert in_camera_fov(means, grid2img, IMG_HW, min_depth=5.0).tolist() == [False]
    fov = MODELS.build(dict(type='LaGSCameraFoV', min_depth=5.0))
    assert isinstance(fov, LaGSCameraFoV) and fov(means, grid2img, IMG_HW).tolist() == [False]
    assert in_camera_fov(torch.zeros(0, 3), grid2img, IMG_HW).shape == (0,)


def test_bad_shapes_are_named():
    grid2img = (INTRINSICS @ FRONT)[None]
    with pytest.raises(ValueError, match=r'means must be \(P, 3\)'):
        in_camera_fov(torch.zeros(4, 2), grid2img, IMG_HW)
    with pytest.raises(ValueError, match=r'grid2img must be \(N, 4, 4\)'):
        in_camera_fov(torch.zeros(4, 3), grid2img[0], IMG_HW)
    with pytest.raises(ValueError, match=r'img_hw must be \(H, W\)'):
        in_camera_fov(torch.zeros(4, 3), grid2img, (80,))
