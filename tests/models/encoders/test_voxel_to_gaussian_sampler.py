import itertools

import pytest
import torch

from lags.models.encoders import VoxelToGaussianSampler, voxel_centres
from lags.structures import GridSpec

RANGE = (-3.2, -3.2, -0.8, 3.2, 3.2, 0.8)  # 16 x 16 x 4 voxels of 0.4 m
GRID = GridSpec(RANGE, (0.4, 0.4, 0.4))
UNIT_GRID = GridSpec((0, 0, 0, 1.6, 1.6, 0.8), (0.4, 0.4, 0.4))


def pooled_candidates(volume: torch.Tensor) -> list[set[int]]:
    """Per sample, the flat index of the max-norm voxel of every 2x2x2 cell (loop reference)."""
    b, _, nx, ny, nz = volume.shape
    norm = volume.norm(dim=1)
    out = []
    for s in range(b):
        cands = set()
        for i, j, k in itertools.product(range(0, nx, 2), range(0, ny, 2), range(0, nz, 2)):
            block = norm[s, i : i + 2, j : j + 2, k : k + 2]
            di, dj, dk = (int(v) for v in torch.nonzero(block == block.max())[0])
            cands.add((i + di) * ny * nz + (j + dj) * nz + (k + dk))
        out.append(cands)
    return out


def make_volume(seed=0, shape=(2, 5, 16, 16, 4)):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize('mode', ['multinomial', 'topk'])
def test_samples_are_distinct_pooled_candidates_with_their_features_and_centres(mode):
    volume = make_volume().requires_grad_()
    sampler = VoxelToGaussianSampler(num_points=100, grid=GRID, train_mode=mode)
    out = sampler(volume)
    assert out['feats'].shape == (2, 100, 5) and out['coords'].shape == (2, 100, 3)
    cands = pooled_candidates(volume.detach())
    for b in range(2):
        idx = out['voxel_index'][b].tolist()
        assert len(set(idx)) == 100, 'a voxel was returned twice'
        assert set(idx) <= cands[b], 'returned a voxel that is not the argmax of its pooled cell'
        torch.testing.assert_close(out['feats'][b], volume.detach()[b].flatten(1)[:, idx].T)
        for n, flat in enumerate(idx[:10]):
            i, j, k = flat // 64, (flat // 4) % 16, flat % 4
            expected = torch.tensor([-3.2 + 0.4 * i + 0.2, -3.2 + 0.4 * j + 0.2, -0.8 + 0.4 * k + 0.2])
            torch.testing.assert_close(out['coords'][b, n], expected)
    out['feats'].sum().backward()
    assert volume.grad.abs().sum() > 0


def test_multinomial_is_deterministic_under_a_seed_and_random_across_seeds():
    volume = make_volume(1)
    sampler = VoxelToGaussianSampler(num_points=64, grid=GRID)
    torch.manual_seed(3)
    a = sampler(volume)['voxel_index']
    torch.manual_seed(3)
    b = sampler(volume)['voxel_index']
    c = sampler(volume, generator=torch.Generator().manual_seed(4))['voxel_index']
    d = sampler(volume, generator=torch.Generator().manual_seed(4))['voxel_index']
    torch.testing.assert_close(a, b)
    torch.testing.assert_close(c, d)
    assert not torch.equal(a, c)


def test_topk_test_mode_is_deterministic_and_takes_the_highest_pooled_priorities():
    volume = make_volume(2)
    sampler = VoxelToGaussianSampler(num_points=30, grid=GRID, test_mode='topk').eval()
    a = sampler(volume)['voxel_index']
    torch.manual_seed(123)
    b = sampler(volume)['voxel_index']
    torch.testing.assert_close(a, b)
    norm = volume.norm(dim=1).flatten(1)
    for s in range(2):
        cand = sorted(pooled_candidates(volume)[s], key=lambda i: -norm[s, i].item())
        assert set(a[s].tolist()) == set(cand[:30])


def test_sampling_follows_priority():
    volume = torch.full((1, 1, 4, 4, 2), 1e-4)
    volume[0, 0, 2, 3, 1] = 1e4  # dominant cell
    sampler = VoxelToGaussianSampler(num_points=1, grid=UNIT_GRID)
    picks = [
        sampler(volume, generator=torch.Generator().manual_seed(s))['voxel_index'].item() for s in range(20)
    ]
    assert picks == [2 * 8 + 3 * 2 + 1] * 20


def test_fewer_positive_cells_than_requested_fills_with_distinct_zero_cells():
    volume = torch.zeros(1, 3, 16, 16, 4)
    hot = [0, 1000 - 1000 % 4 + 3, 16 * 16 * 4 - 1]
    for h in hot:
        volume[0, :, h // 64, (h // 4) % 16, h % 4] = 1.0
    out = VoxelToGaussianSampler(num_points=10, grid=GRID)(volume)
    idx = out['voxel_index'][0].tolist()
    assert len(idx) == 10 and len(set(idx)) == 10
    assert set(hot) <= set(idx)
    assert set(idx) <= pooled_candidates(volume)[0]


def test_grid_with_fewer_cells_than_points_returns_every_cell():
    volume = make_volume(3, (1, 2, 4, 4, 2))  # 2 x 2 x 1 = 4 pooled cells
    out = VoxelToGaussianSampler(num_points=10, grid=UNIT_GRID)(volume)
    assert out['voxel_index'].shape == (1, 4)
    assert set(out['voxel_index'][0].tolist()) == pooled_candidates(volume)[0]


def test_voxel_centres_and_bad_config():
    c = voxel_centres(torch.tensor([0, 5]), (2, 2, 2), (0.0, 0.0, 0.0, 2.0, 2.0, 2.0))
    torch.testing.assert_close(c, torch.tensor([[0.5, 0.5, 0.5], [1.5, 0.5, 1.5]]))
    with pytest.raises(ValueError, match='train_mode'):
        VoxelToGaussianSampler(grid=GRID, train_mode='uniform')
    with pytest.raises(ValueError, match='volume'):
        VoxelToGaussianSampler(grid=GRID)(torch.zeros(2, 3, 4))
    with pytest.raises(TypeError, match='grid'):
        VoxelToGaussianSampler(num_points=4)


def test_a_coarser_pyramid_level_covers_the_same_grid_range():
    # An 8 x 8 x 2 level of the 16 x 16 x 4 grid: 0.8 m cells over the same range, so the only cell
    # of a one-hot volume at (7, 0, 1) has its centre at (-3.2 + 7.5 * 0.8, -3.2 + 0.4, -0.8 + 1.5 * 0.8).
    volume = torch.zeros(1, 1, 8, 8, 2)
    volume[0, 0, 7, 0, 1] = 1.0
    sampler = VoxelToGaussianSampler(num_points=1, grid=GRID.to_dict(), test_mode='topk').eval()
    assert sampler.grid == GRID
    out = sampler(volume)
    assert out['voxel_index'].item() == 7 * 16 + 0 * 2 + 1
    torch.testing.assert_close(out['coords'][0, 0], torch.tensor([2.8, -2.8, 0.4]))


def test_test_seed_makes_eval_draws_independent_of_the_global_generator():
    volume = make_volume()
    sampler = VoxelToGaussianSampler(num_points=40, grid=GRID, test_seed=7).eval()
    torch.manual_seed(0)
    first = sampler(volume)['voxel_index']
    torch.manual_seed(123)
    torch.rand(1000)  # other consumers of the global generator change nothing
    again = sampler(volume)['voxel_index']
    assert torch.equal(first, again)
    # The same draw as an explicit generator with that seed; another seed draws other voxels.
    expected = sampler(volume, generator=torch.Generator().manual_seed(7))['voxel_index']
    assert torch.equal(first, expected)
    other = VoxelToGaussianSampler(num_points=40, grid=GRID, test_seed=8).eval()(volume)['voxel_index']
    assert not torch.equal(first, other)
    # Training keeps drawing from the global generator.
    sampler.train()
    torch.manual_seed(1)
    a = sampler(volume)['voxel_index']
    torch.manual_seed(2)
    b = sampler(volume)['voxel_index']
    assert not torch.equal(a, b)
