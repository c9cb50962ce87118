import pytest
import torch
from mmdet3d.registry import MODELS

from lags.models.encoders import COTREncoder
from lags.models.layers import project_points
from lags.structures import GridSpec
from tests.models.samples import batch_samples

from ._helpers import IMG_SHAPE, small_scene
from .test_latent_gaussian_encoder import SMALL, C, small_cfg

COTR_SMALL = dict(
    type='COTREncoder',
    in_channels=16,
    num_layers=2,
    embed_dims=C,
    layer=dict(num_heads=4, num_points=2, ffn_channels=48, sca_cfg=dict(num_heads=4, num_points=2)),
    pos_embed=dict(num_frequencies=4),
    merge=dict(pyramid_channels=(8, 12, 16), main_level=2, decoder_channels=(C, 12, 16), up_channels=(8, 12)),
    grid=SMALL,
)


def test_cotr_is_a_drop_in_with_the_same_call_and_output_type():
    torch.manual_seed(0)
    cotr = MODELS.build(COTR_SMALL)
    lags_enc = MODELS.build(small_cfg())
    pyramid, img_feats, lidar2img = small_scene(channels=C)
    out = cotr(pyramid, img_feats, lidar2img, IMG_SHAPE)
    ref = lags_enc(pyramid, img_feats, lidar2img, IMG_SHAPE)
    assert type(out) is type(ref)
    assert out.voxel_feats.shape == ref.voxel_feats.shape == (1, C, 16, 16, 4)
    assert out.gaussians is None and out.coarse_feats is None and out.coarse_means is None
    assert not cotr.provides_coarse_gaussians
    assert cotr.loss(out, batch_samples(gt_pano_sem=torch.zeros(1, 16, 16, 4).long())) == {}
    out.voxel_feats.square().mean().backward()
    for name, t in [(f'V{i}', v) for i, v in enumerate(pyramid)] + [('img_feats', img_feats[0])]:
        assert t.grad is not None and t.grad.abs().sum() > 0, f'no gradient reaches {name}'


# ---------------------------------------------------------- the layer's 3D deformable self-attention
# An unequal grid, so that a wrong axis order of the volume moves the neighbours.
NB_GRID = (8, 7, 4)
NB_VOXEL = (0.4, 0.4, 0.4)
NB_RANGE = (-1.6, -1.4, -0.8, 1.6, 1.4, 0.8)
NB_HEADS, NB_POINTS = 4, 2
# An output counts as changed above this (the perturbation moves neighbours by ~1e-1; float
# rounding of the exact voxel-centre samples below leaks ~1e-7).
CHANGED_ATOL = 1e-3


def _cotr_layer(**overrides):
    """LaGSCOTRVoxelLayer at test size. The one place that hands it the grid: issue 16 gives the
    constructor ``grid=GridSpec(...)`` (today it takes no grid argument)."""
    import inspect

    cfg = dict(
        type='LaGSCOTRVoxelLayer',
        embed_dims=C,
        num_heads=NB_HEADS,
        num_points=NB_POINTS,
        ffn_channels=2 * C,
        sca_cfg=dict(num_heads=NB_HEADS, num_points=2),
    )
    params = inspect.signature(MODELS.get('LaGSCOTRVoxelLayer').__init__).parameters
    if 'grid' in params:
        from lags.structures.grid_spec import GridSpec

        cfg['grid'] = GridSpec(NB_RANGE, NB_VOXEL)
    elif 'occ_range' in params:
        cfg['occ_range'] = NB_RANGE
    cfg.update(overrides)
    return MODELS.build(cfg).eval()


def _layer_inputs(seed: int = 0) -> dict:
    """Voxel features (1, X*Y*Z, C) flattened x-major, their embeddings, normalised centres and their
    reference points in two cameras."""
    from lags.models.encoders.voxel_to_gaussian_sampler import voxel_centres

    gen = torch.Generator().manual_seed(seed)
    n = NB_GRID[0] * NB_GRID[1] * NB_GRID[2]
    coords = voxel_centres(torch.arange(n), NB_GRID, NB_RANGE)[None]
    lo, hi = torch.tensor(NB_RANGE[:3]), torch.tensor(NB_RANGE[3:])
    _, img_feats, lidar2img = small_scene(channels=C, seed=seed)
    ref_points, ref_valid = project_points(coords, lidar2img, IMG_SHAPE)
    return dict(
        query=torch.randn(1, n, C, generator=gen),
        query_pos=torch.randn(1, n, C, generator=gen),
        ref01=(coords - lo) / (hi - lo),
        img_feats=[f.detach() for f in img_feats],
        ref_points=ref_points,
        ref_valid=ref_valid,
    )


def _run_layer(layer, inputs: dict, query: torch.Tensor | None = None) -> torch.Tensor:
    """The layer's call (the one place its signature appears): (1, X*Y*Z, C)."""
    with torch.no_grad():
        return layer(
            inputs['query'] if query is None else query,
            inputs['query_pos'],
            inputs['ref01'],
            NB_GRID,
            inputs['img_feats'],
            inputs['ref_points'],
            inputs['ref_valid'],
        )


def _flat(ijk) -> int:
    return (ijk[0] * NB_GRID[1] + ijk[1]) * NB_GRID[2] + ijk[2]


def _changed_voxels(layer, inputs: dict, voxel: tuple[int, int, int]) -> tuple[set, torch.Tensor]:
    """Voxels (i, j, k) whose output moves when the feature of ``voxel`` is perturbed, and the
    per-voxel change (X, Y, Z)."""
    base = _run_layer(layer, inputs)
    query = inputs['query'].clone()
    query[0, _flat(voxel)] += 3.0 * torch.randn(C, generator=torch.Generator().manual_seed(1))
    change = (_run_layer(layer, inputs, query) - base).abs().amax(-1)[0].reshape(NB_GRID)
    return {tuple(ijk) for ijk in (change > CHANGED_ATOL).nonzero().tolist()}, change


def _set_offsets(layer, offsets_hp3: torch.Tensor) -> None:
    """Make the self-attention's sampling offsets (heads, points, 3) voxels, independent of the query."""
    attn = layer.self_attn
    with torch.no_grad():
        attn.sampling_offsets.weight.zero_()
        attn.sampling_offsets.bias.copy_(offsets_hp3.flatten())


def test_cotr_layer_voxels_read_the_neighbours_their_offsets_point_at():
    torch.manual_seed(0)
    layer = _cotr_layer()
    # one offset per head (voxels, order x, y, z), shared by its points
    head_offsets = torch.tensor([[2.0, 0, 0], [0, -1, 0], [0, 0, 1], [-1, 1, 0]])
    _set_offsets(layer, head_offsets[:, None, :].expand(NB_HEADS, NB_POINTS, 3))
    v = (3, 2, 1)
    changed, change = _changed_voxels(layer, _layer_inputs(), v)
    # voxel u samples the centre of u + offset, so exactly the voxels v - offset read v
    readers = {tuple(int(a - o) for a, o in zip(v, off.tolist())) for off in head_offsets}
    assert readers == {(1, 2, 1), (3, 3, 1), (3, 2, 0), (4, 1, 1)}
    assert changed == readers | {v}, f'changed {sorted(changed)}, expected {sorted(readers | {v})}'
    assert min(change[u].item() for u in readers) > 10 * CHANGED_ATOL


def test_cotr_layer_reaches_its_sampling_neighbourhood_and_no_further():
    torch.manual_seed(0)
    layer = _cotr_layer()
    inputs = _layer_inputs()
    # the initial offsets (query-independent: the offset weights start at zero), heads x points x 3
    offsets = layer.self_attn.sampling_offsets.bias.detach().view(NB_HEADS, NB_POINTS, 3)
    assert layer.self_attn.sampling_offsets.weight.abs().max() == 0
    v = (4, 3, 2)
    changed, _ = _changed_voxels(layer, inputs, v)
    # voxel u reads v trilinearly iff |u + o - v| < 1 along every axis for one of its offsets o;
    # the voxel nearest to v - o (|u + o - v| <= 0.5) gives v a weight >= 1/8
    nearest = set()
    for o in offsets.reshape(-1, 3):
        u = tuple(int(round(a - b)) for a, b in zip(v, o.tolist()))
        if all(0 <= u[d] < NB_GRID[d] for d in range(3)):
            nearest.add(u)
    assert len(nearest - {v}) >= NB_HEADS, nearest  # the test sees several distinct neighbours
    assert nearest <= changed, f'neighbours {sorted(nearest - changed)} do not see voxel {v}'
    reach = offsets.abs().max().item() + 1.0  # voxels
    far = [u for u in changed if max(abs(a - b) for a, b in zip(u, v)) >= reach]
    assert not far, f'voxels {far} beyond the sampling reach ({reach:.2f} voxels) changed'
    # and far voxels exist in this grid, so "no further" is a real check
    assert max(NB_GRID[d] - 1 - v[d] for d in range(2)) >= reach


def test_cotr_layer_voxels_attend_to_the_cameras():
    torch.manual_seed(0)
    layer = _cotr_layer()
    inputs = _layer_inputs()
    base = _run_layer(layer, inputs)
    other = dict(inputs, img_feats=[torch.randn_like(inputs['img_feats'][0])])
    assert not torch.allclose(_run_layer(layer, other), base)


def test_cotr_defaults_and_bad_input():
    cotr = COTREncoder(grid=GridSpec((-40.0, -40.0, -1.0, 40.0, 40.0, 5.4), (0.4, 0.4, 0.4)))
    assert len(cotr.layers) == 1 and cotr.merge.main_level == 2
    with pytest.raises(ValueError, match='compact_level'):
        cotr([torch.zeros(1, 32, 4, 4, 2)], [], torch.eye(4)[None, None], IMG_SHAPE)
