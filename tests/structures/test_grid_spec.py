"""GridSpec: derived shape and corners, validation, config coercion, tensor forms, normalisation."""

import dataclasses

import pytest
import torch

from lags.structures import GRID_FRAMES, GridSpec

PAPER = GridSpec((-40.0, -40.0, -1.0, 40.0, 40.0, 5.4), (0.4, 0.4, 0.4))


def test_paper_grid_shape_corners_and_extent():
    assert PAPER.shape == (200, 200, 16)
    assert PAPER.min == (-40.0, -40.0, -1.0) and PAPER.max == (40.0, 40.0, 5.4)
    assert PAPER.size == pytest.approx((80.0, 80.0, 6.4), abs=1e-12)
    assert PAPER.frame == 'lidar' and GRID_FRAMES == ('lidar', 'ego')


def test_anisotropic_grid_and_float_conversion():
    # x: 6 / 0.5 = 12, y: 4 / 2 = 2, z: 3 / 0.25 = 12 voxels; ints become floats.
    grid = GridSpec((0, -2, -1, 6, 2, 2), (0.5, 2, 0.25), frame='ego')
    assert grid.shape == (12, 2, 12)
    assert grid.range == (0.0, -2.0, -1.0, 6.0, 2.0, 2.0) and all(isinstance(v, float) for v in grid.range)
    assert grid.voxel_size == (0.5, 2.0, 0.25) and grid.frame == 'ego'


@pytest.mark.parametrize(
    'rng, vox, frame, match',
    [
        ((0.0, 0.0, 1.0, 1.0), (0.5, 0.5, 0.5), 'lidar', 'range needs 6 values'),
        ((0, 0, 0, 1, 1, 1), (0.5, 0.5), 'lidar', 'voxel_size 3'),
        ((0, 0, 0, 1.0, 1, 1), (0.3, 0.5, 0.5), 'lidar', 'along x'),
        ((0, 0, 0, 1, -1, 1), (0.5, 0.5, 0.5), 'lidar', 'along y'),
        ((0, 0, 0, 1, 1, 1), (0.5, 0.5, 0.0), 'lidar', 'along z'),
        ((0, 0, 0, 1, 1, 1), (0.5, 0.5, 2.0), 'lidar', 'along z'),  # less than one voxel
        ((0, 0, 0, 1, 1, 1), (0.5, 0.5, 0.5), 'global', "frame 'global' is unknown"),
    ],
)
def test_bad_grids_raise_naming_the_fault(rng, vox, frame, match):
    with pytest.raises(ValueError, match=match):
        GridSpec(rng, vox, frame)


def test_frozen_hashable_and_compared_by_value():
    with pytest.raises(dataclasses.FrozenInstanceError):
        PAPER.voxel_size = (0.2, 0.2, 0.2)
    same = GridSpec([-40, -40, -1, 40, 40, 5.4], [0.4] * 3)
    assert same == PAPER and hash(same) == hash(PAPER)
    assert GridSpec(PAPER.range, PAPER.voxel_size, 'ego') != PAPER


def test_coerce_from_config_dict_and_back():
    assert GridSpec.coerce(PAPER) is PAPER
    cfg = dict(range=[-40, -40, -1, 40, 40, 5.4], voxel_size=[0.4, 0.4, 0.4])
    assert GridSpec.coerce(cfg) == PAPER
    assert GridSpec.coerce(dict(cfg, frame='ego')).frame == 'ego'
    assert PAPER.to_dict() == dict(range=list(PAPER.range), voxel_size=[0.4] * 3, frame='lidar')
    assert GridSpec.coerce(PAPER.to_dict()) == PAPER
    with pytest.raises(ValueError, match=r"\['range', 'shape', 'voxel_size'\]"):
        GridSpec.coerce(dict(cfg, shape=(200, 200, 16)))
    with pytest.raises(ValueError, match=r"needs keys range and voxel_size.*\['range'\]"):
        GridSpec.coerce(dict(range=cfg['range']))
    with pytest.raises(TypeError, match='GridSpec or a dict'):
        GridSpec.coerce((-40, -40, -1, 40, 40, 5.4))


@pytest.mark.parametrize('dtype', [torch.float32, torch.float64, torch.bfloat16])
def test_tensor_forms_are_computed_in_the_requested_dtype(dtype):
    lo, size = PAPER.min_tensor(dtype=dtype), PAPER.size_tensor(dtype=dtype)
    vox = PAPER.voxel_size_tensor(dtype=dtype)
    assert lo.dtype == size.dtype == vox.dtype == dtype and lo.shape == size.shape == vox.shape == (3,)
    assert torch.equal(lo, torch.tensor([-40.0, -40.0, -1.0], dtype=dtype))
    # max - min in dtype itself (what the modules' float32 buffers held), not a float64 difference.
    hi = torch.tensor([40.0, 40.0, 5.4], dtype=dtype)
    assert torch.equal(size, hi - lo)
    assert torch.equal(vox, torch.tensor([0.4] * 3, dtype=dtype))


def test_normalise_and_denormalise_hand_values():
    grid = GridSpec((0.0, -2.0, -1.0, 8.0, 2.0, 1.0), (0.5, 0.5, 0.5))
    pts = torch.tensor([[0.0, -2.0, -1.0], [8.0, 2.0, 1.0], [2.0, 0.0, 0.5], [10.0, -4.0, 0.0]])
    expected = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.25, 0.5, 0.75], [1.25, -0.5, 0.5]])
    out = grid.normalise(pts)
    assert torch.equal(out, expected), 'not clamped, exact for these values'
    assert torch.equal(grid.denormalise(expected), pts)
    assert grid.normalise(pts.double()).dtype == torch.float64
