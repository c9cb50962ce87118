"""Parity of ``lags.ops.gaussian_splat`` / ``GaussianSplatter`` with the release's splat fixture
(``GaussianFeatureAggregator`` + ``vsplat3d``, re-typed from ``aggregate.cu``).

Everything (grid, options, probes, counts) comes from the sidecar and the npz, so the test runs
unchanged on another seed. The fixture's volumes are [B, C, Z, Y, X]; ours are (B, C, X, Y, Z).
Float64: the exact float64 grid of the sidecar's config (the fixture's float64 reference uses exact
centres), rtol 1e-10. Float32: ``GaussianSplatter`` with its float32 grid buffers, as the model
runs, atol 1e-5 * max|ref| (FIXTURES.md: ``__expf`` and float32 S^-1). Every CPU engine (the chunked
PyTorch path and the fused C++ kernel); the Triton engine runs these checks in
tests/ops/test_gaussian_splat_triton.py under its interpreter.
"""

from __future__ import annotations

import os.path as osp

import numpy as np
import pytest
import torch
from mmengine.config import Config

from lags.models.encoders import GaussianSplatter
from lags.ops import gaussian_splat
from lags.ops.cpu_kernels import load_splat_kernel
from lags.ops.gaussian_splat import gaussian_precision, pdf_weight_scale
from lags.structures import GridSpec
from tests.conftest import REPO_ROOT
from tests.parity.official import Fixture
from tests.parity.official import _close as close

STAGE = 'splat'
#: (rtol, atol_scale) per dtype (FIXTURES.md "Suggested test tolerances"; atol = atol_scale * max|ref|).
TOLERANCES = {torch.float64: (1e-10, 1e-13), torch.float32: (0.0, 1e-5)}
#: The fixture's volume outputs -> our SplatStats / output names.
VOLUMES = ('features', 'features_ungated', 'occupancy', 'density', 'prob_sum')
#: Under configs/: the paper model (and R50 by inheritance) and the smoke model.
PAPER_MODELS = ('_base_/models/lags_v99.py', 'lags/lags-smoke_r18_1xb1-30e_synthetic-stage1.py')


@pytest.fixture(scope='module')
def fixture() -> Fixture:
    return Fixture(STAGE)


def options(fixture: Fixture) -> dict:
    """The op's options from the sidecar's config (the release's values)."""
    cfg = fixture.sidecar['config']
    assert cfg['aggregation_mode'] == 'merged' and cfg['opacity_mode'] == 'decoded', cfg
    assert cfg['default_value'] == 0.0, 'a non-zero default feature value is not supported'
    return dict(
        cutoff=None,
        scale_multiplier=cfg['scale_multiplier'],
        min_radius=int(cfg['min_radius']),
        weight_eps=cfg['epsilon_float32'],  # the release runs the float32 kernel, also in our float64
        opacity_threshold=cfg['opacity_threshold'],
    )


def grid_spec(fixture: Fixture) -> GridSpec:
    cfg = fixture.sidecar['config']
    grid = GridSpec(tuple(cfg['voxel_range']), tuple(cfg['voxel_size']))
    assert grid.shape == tuple(cfg['grid_xyz']) == tuple(int(v) for v in fixture.npz['output:grid_size_xyz'])
    return grid


def inputs(fixture: Fixture, dtype: torch.dtype) -> list[torch.Tensor]:
    """(1, G, .) means, scales, rotations (w, x, y, z), opacities (1, G), features."""
    names = ('means', 'scales', 'rotations_wxyz', 'opacities', 'features')
    return [fixture.input(n, dtype).unsqueeze(0) for n in names]


def to_fixture_layout(volume: torch.Tensor) -> torch.Tensor:
    """(B, X, Y, Z) or (B, C, X, Y, Z) -> the fixture's [B, C, Z, Y, X]."""
    if volume.dim() == 4:
        volume = volume.unsqueeze(1)
    return volume.permute(0, 1, 4, 3, 2)


def run(fixture: Fixture, dtype: torch.dtype, backend: str):
    """occ, feat and the stats of our splat on the fixture's inputs.

    float64: the op with the config's exact float64 grid; float32: GaussianSplatter (float32 grid
    buffers, the model's path), its stats from the op with the same float32 grid.
    """
    args = inputs(fixture, dtype)
    grid = grid_spec(fixture)
    if dtype == torch.float64:
        return gaussian_splat(
            *args,
            grid.min,
            grid.voxel_size,
            grid.shape,
            backend=backend,
            return_stats=True,
            **options(fixture),
        )
    splatter = GaussianSplatter(grid=grid, backend=backend, **options(fixture))
    occ, feat = splatter(*args)
    gmin, vsize = grid.min_tensor(dtype=torch.float32), grid.voxel_size_tensor(dtype=torch.float32)
    occ_op, feat_op, stats = gaussian_splat(
        *args, gmin, vsize, grid.shape, backend=backend, return_stats=True, **options(fixture)
    )
    assert torch.equal(occ, occ_op) and torch.equal(feat, feat_op)  # the module is the op
    return occ, feat, stats


def check_volumes(fixture: Fixture, dtype: torch.dtype, backend: str) -> None:
    """The five volumes and the per-Gaussian integers against the fixture (used by the Triton tests)."""
    rtol, atol_scale = TOLERANCES[dtype]
    occ, feat, stats = run(fixture, dtype, backend)
    assert occ.dtype == dtype and feat.dtype == dtype
    ours = dict(
        features=feat,
        features_ungated=stats.features_ungated,
        occupancy=occ,
        density=stats.density,
        prob_sum=stats.weight_sum,
    )
    for name in VOLUMES:
        fixture.check(name, to_fixture_layout(ours[name]), rtol=rtol, atol_scale=atol_scale)
    # Integer structure (float32 in both dtypes): centre voxel, radius, cube size, dropped Gaussians.
    npz = fixture.npz
    assert stats.centre[0].tolist() == npz['output:gaussian_centre_voxel_xyz'].tolist()
    assert stats.radius[0].tolist() == npz['output:gaussian_radius'].tolist()
    assert stats.radius[0].tolist() == list(fixture.sidecar['checks']['radius_float32'])
    shape = torch.tensor(grid_spec(fixture).shape)
    first = (stats.centre[0] - stats.radius[0, :, None]).clamp(min=0)
    stop = torch.minimum(stats.centre[0] + stats.radius[0, :, None] + 1, shape)
    count = (stop - first).prod(-1) * stats.kept[0]
    assert count.tolist() == npz['output:gaussian_cube_voxel_count'].tolist()
    # Voxel counts of the sidecar's checks.
    checks = fixture.sidecar['checks']
    covered = occ > 0
    assert covered.numel() == checks['voxels']
    assert int(covered.sum()) == checks['covered_voxels'] and int((~covered).sum()) == checks['empty_voxels']
    gated_off = covered & (stats.weight_sum <= options(fixture)['weight_eps'])
    assert int(gated_off.sum()) == checks['voxels_with_occupancy_but_prob_sum_le_1e-8']


@pytest.fixture(params=['torch', 'cpp'])
def backend(request) -> str:
    if request.param == 'cpp':
        load_splat_kernel(required=True)
    return request.param


@pytest.mark.parametrize('dtype', [torch.float64, torch.float32])
def test_volumes_and_per_gaussian_integers(fixture, backend, dtype):
    check_volumes(fixture, dtype, backend)


@pytest.mark.parametrize('dtype', [torch.float64, torch.float32])
def test_precision_and_pdf_constant(fixture, dtype):
    """S^-1 as (a11, a22, a33, a12, a23, a13) and sqrt(idet) * (2 pi)^-1.5 * opacity (our weight scale)."""
    rtol, atol_scale = TOLERANCES[dtype]
    means, scales, rotations, opacities, _ = inputs(fixture, dtype)
    precision, _ = gaussian_precision(scales[0], rotations[0])
    icov = precision.flatten(1)[:, [0, 4, 8, 1, 5, 2]]
    ref = torch.from_numpy(fixture.npz['output:gaussian_icov6_a11_a22_a33_a12_a23_a13'])
    close('splat:gaussian_icov6', icov.double(), ref, rtol, atol_scale)
    idet = torch.from_numpy(fixture.npz['output:gaussian_idet'])
    normaliser = fixture.sidecar['config']['normaliser']
    expected = opacities[0].double() * normaliser * idet.sqrt()
    ours = pdf_weight_scale(opacities[0], scales[0]).double()
    torch.testing.assert_close(ours, expected, rtol=rtol if dtype == torch.float64 else 1e-6, atol=0)


def _probe_rows(fixture: Fixture, dtype: torch.dtype, stats) -> dict[str, torch.Tensor]:
    """Our (probe, Gaussian) rows: every kept Gaussian whose cube holds the probe voxel, ascending."""
    grid = grid_spec(fixture)
    means, scales, rotations, opacities, _ = inputs(fixture, dtype)
    precision, _ = gaussian_precision(scales[0], rotations[0])
    weight_scale = pdf_weight_scale(opacities[0], scales[0])
    centre, radius, kept = stats.centre[0], stats.radius[0], stats.kept[0]
    gmin = torch.tensor(grid.min, dtype=dtype)
    vsize = torch.tensor(grid.voxel_size, dtype=dtype)
    rows = {k: [] for k in ('probe', 'gaussian', 'mahalanobis_sq', 'power', 'prob', 'weight_normalized')}
    eps = options(fixture)['weight_eps']
    for p, voxel in enumerate(fixture.npz['output:probe_voxel_xyz'].tolist()):
        v = torch.tensor(voxel)
        inside = ((v - centre).abs() <= radius[:, None]).all(-1) & kept
        weight_sum = float(stats.weight_sum[0, voxel[0], voxel[1], voxel[2]])
        for g in torch.nonzero(inside).squeeze(1).tolist():
            d = means[0, g] - (gmin + (v.to(dtype) + 0.5) * vsize)
            q = d @ precision[g] @ d
            power = torch.exp(-0.5 * q)
            prob = weight_scale[g] * power
            for key, value in zip(
                rows, (p, g, q, power, prob, prob / weight_sum if weight_sum > eps else 0.0)
            ):
                rows[key].append(float(value))
    return {k: torch.tensor(v, dtype=torch.float64) for k, v in rows.items()}


@pytest.mark.parametrize('dtype', [torch.float64, torch.float32])
def test_probe_contributors(fixture, backend, dtype):
    """Each probe voxel's contributors (ids exact) with their q, power, weight and normalised weight;
    their sums agree with the engine's volumes at that voxel."""
    rtol, atol_scale = TOLERANCES[dtype]
    occ, feat, stats = run(fixture, dtype, backend)
    rows = _probe_rows(fixture, dtype, stats)
    npz = fixture.npz
    assert rows['probe'].long().tolist() == npz['output:probe_contrib_probe'].tolist()
    assert rows['gaussian'].long().tolist() == npz['output:probe_contrib_gaussian'].tolist()
    for key in ('mahalanobis_sq', 'power', 'prob', 'weight_normalized'):
        ref = torch.from_numpy(npz[f'output:probe_contrib_{key}'])
        # The rows span many decades: the stated atol (atol_scale * max|ref|), and in float32 also
        # 1e-4 relative per row (float32 S^-1 and exp), so that small rows are checked too.
        tol = rtol if dtype == torch.float64 else 1e-4
        close(f'splat:probe_contrib_{key}', rows[key], ref, tol, atol_scale)
    for p, (voxel, meta) in enumerate(zip(npz['output:probe_voxel_xyz'].tolist(), fixture.sidecar['probes'])):
        assert voxel == meta['voxel_xyz']
        mine = rows['probe'] == p
        assert rows['gaussian'][mine].long().tolist() == meta['contributors']
        x, y, z = voxel
        power = rows['power'][mine]
        tol = dict(rtol=1e-10, atol=1e-15) if dtype == torch.float64 else dict(rtol=1e-5, atol=1e-12)
        torch.testing.assert_close(
            float(stats.weight_sum[0, x, y, z]), float(rows['prob'][mine].sum()), **tol
        )
        torch.testing.assert_close(float(stats.weight_sum[0, x, y, z]), meta['prob_sum'], **tol)
        torch.testing.assert_close(float(stats.density[0, x, y, z]), float(power.sum()), **tol)
        torch.testing.assert_close(float(occ[0, x, y, z]), float(1 - torch.prod(1 - power)), **tol)
        torch.testing.assert_close(float(occ[0, x, y, z]), meta['occupancy'], **tol)
        assert bool(stats.weight_sum[0, x, y, z] > options(fixture)['weight_eps']) == meta['features_valid']
        if not meta['features_valid']:
            assert feat[0, :, x, y, z].abs().max() == 0


def _changed(a, b, threshold: float) -> int:
    """Voxels where the occupancy or any feature channel differs by more than ``threshold``."""
    (occ_a, feat_a), (occ_b, feat_b) = a, b
    changed = ((occ_a - occ_b).abs() > threshold)[0] | ((feat_a - feat_b).abs() > threshold).any(1)[0]
    return int(changed.sum())


@pytest.mark.parametrize(
    ('rule', 'change'),
    [
        ('mahalanobis_cutoff_3sigma', dict(cutoff=3.0)),
        ('eps_float64_1em15', dict(weight_eps=1e-15)),
        ('keep_zero_opacity', dict(opacity_threshold=-1.0)),
    ],
)
def test_the_former_rules_change_what_the_sidecar_says(fixture, rule, change):
    """Our options set to the wrong rules of the sidecar change the volumes as it records (float64):
    the release's cube without a cutoff is what the default (and the paper configs) computes."""
    grid = grid_spec(fixture)
    args = inputs(fixture, torch.float64)
    release = gaussian_splat(*args, grid.min, grid.voxel_size, grid.shape, **options(fixture))
    wrong = gaussian_splat(*args, grid.min, grid.voxel_size, grid.shape, **{**options(fixture), **change})
    expected = fixture.sidecar['checks'][
        'what_each_wrong_rule_changes_vs_release (float64, max abs diff / voxels changed)'
    ]
    record = expected[rule]
    # The sidecar does not say what "changed" means: its count lies between the voxels that change at
    # all and those that change by more than 1e-12 (seed A: 3214 / 3206 / 3200 for the cutoff).
    assert _changed(release, wrong, 1e-12) <= record['voxels_changed'] <= _changed(release, wrong, 0.0)
    for ours, key in ((release[0], 'max_abs_diff_occupancy'), (release[1], 'max_abs_diff_features')):
        theirs = wrong[0] if key.endswith('occupancy') else wrong[1]
        assert float((ours - theirs).abs().max()) == pytest.approx(record[key], rel=1e-9, abs=1e-12)


def test_bf16_feature_sums_are_not_emulated(fixture):
    """The release sums bf16 features in bf16 under bf16-mixed precision; ours upcasts them (float32
    sums): our float32 features differ from ``features_bf16_emulated`` by no more than the sidecar's
    bf16-vs-float64 error (plus our float32 tolerance), and the stored bf16 volume is not ours."""
    occ, feat, _ = run(fixture, torch.float32, 'torch')
    ref64 = torch.from_numpy(fixture.npz['output:features'])
    bf16 = torch.from_numpy(fixture.npz['output:features_bf16_emulated'])
    scale = float(ref64.abs().max())
    stated = fixture.sidecar['bf16_emulated_vs_float64_max_rel_err']['features']
    assert float((bf16 - ref64).abs().max()) / scale == pytest.approx(stated, rel=1e-6)
    diff = float((to_fixture_layout(feat).double() - bf16).abs().max()) / scale
    assert 1e-5 < diff <= stated + TOLERANCES[torch.float32][1]


@pytest.mark.parametrize('name', PAPER_MODELS)
def test_model_configs_splat_like_the_release(fixture, name):
    """The paper configs' (and the smoke model's) splatter options are the sidecar's."""
    cfg = Config.fromfile(osp.join(REPO_ROOT, 'configs', name))
    splatter = cfg.model.encoder.splatter
    for key, value in options(fixture).items():
        assert splatter.get(key, 'absent') == value, (name, key)


def test_fixture_is_not_trivial(fixture):
    """The inputs hold the cases the sidecar lists (opacity 0, Gaussians outside the grid)."""
    kinds = fixture.sidecar['inputs']['gaussian_kinds']
    assert len(kinds) == fixture.npz['input:means'].shape[0]
    assert (fixture.npz['input:opacities'] == 0).sum() >= 1
    assert np.isfinite(fixture.npz['output:features']).all()
