"""``tools/render_gaussians.py``: PCA colours and BEV pictures whose colours follow the data."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from tests.apis.world import SMALL_MODEL, SMOKE_S2, VAL_INFOS, shared_inferencer, shared_world, tool

RANGE = (-4.0, -4.0, -1.0, 4.0, 4.0, 3.0)


@pytest.fixture(scope='module')
def rg():
    return tool('render_gaussians')


def test_pca_colours_follow_the_features(rg):
    rng = np.random.default_rng(0)
    direction = rng.normal(size=16)
    feats = np.concatenate([np.tile(direction, (5, 1)), np.tile(-direction, (5, 1))])
    feats += rng.normal(scale=1e-3, size=feats.shape)
    colours = rg.pca_colours(feats)
    assert colours.shape == (10, 3) and colours.min() >= 0 and colours.max() <= 1
    # equal features -> (nearly) equal colours; opposite features -> opposite ends of component 1
    assert np.abs(colours[:5] - colours[0]).max() < 0.05 and np.abs(colours[5:] - colours[5]).max() < 0.05
    assert abs(colours[0, 0] - colours[5, 0]) > 0.9
    with pytest.raises(ValueError, match=r'\(G, C\)'):
        rg.pca_colours(np.zeros(3))


def test_bev_scatter_draws_each_gaussian_in_its_colour_and_size(rg):
    means = np.array([[2.0, 0.0, 0.0], [-2.0, 0.0, 0.0], [0.0, 2.0, 1.0]])
    scales = np.array([[0.5, 0.5, 0.5], [0.2, 0.2, 0.2], [0.3, 0.3, 0.3]])
    feats = np.eye(3) * 10
    image = rg.render_gaussians_bev(means, scales, feats, RANGE, pixel_size=0.1)
    assert image.shape == (80, 80, 3)
    expected = (rg.pca_colours(feats)[:, ::-1] * 255).round().astype(np.uint8)
    # x forward is up, y left is left: (x=2, y=0) -> row 20, col 40
    for (r, c), colour in zip([(20, 40), (60, 40), (40, 20)], expected):
        np.testing.assert_array_equal(image[r, c], colour)
    # radius follows the scale: 0.5 m -> 5 px, 0.2 m -> 2 px
    assert (image[20, 44] == expected[0]).all() and (image[60, 44] == 255).all()
    assert (image[0, 0] == 255).all()  # background


def test_occupancy_bev_is_bright_where_occupied(rg):
    occ = np.zeros((10, 12, 4), np.float32)
    occ[1, 2, 3] = 1.0
    image = rg.render_occupancy_bev(occ)
    assert image.shape == (10, 12, 3)
    bright, dark = image[10 - 1 - 1, 12 - 1 - 2], image[5, 5]
    assert int(bright.sum()) > int(dark.sum())
    with pytest.raises(ValueError, match='X, Y, Z'):
        rg.render_occupancy_bev(np.zeros((3, 3)))


def test_cli_writes_non_empty_pngs_of_a_frame(rg, tmp_path_factory, tmp_path):
    world = shared_world(tmp_path_factory)
    inferencer = shared_inferencer(world)
    ckpt = tmp_path / 'w.pth'
    torch.save({'state_dict': inferencer.model.state_dict()}, ckpt)
    opts = [f'{k}={v}' for k, v in SMALL_MODEL.items()]
    paths = rg.main(
        [
            SMOKE_S2,
            str(ckpt),
            '--ann-file',
            f'{world}/{VAL_INFOS}',
            '--out',
            str(tmp_path),
            '--cfg-options',
            *opts,
        ]
    )
    assert len(paths) == 2 and all(p.endswith('.png') for p in paths)
    bev, occ = (cv2.imread(p) for p in paths)
    # 16 m at 0.1 m per pixel; Gaussians drawn (not all background); occupancy on the 40 x 40 grid
    assert bev.shape == (160, 160, 3) and (bev != 255).any(axis=2).mean() > 0.05
    assert occ.shape == (40, 40, 3) and occ.std() > 0
