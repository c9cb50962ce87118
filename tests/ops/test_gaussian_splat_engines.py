"""The two engines of gaussian_splat (chunked PyTorch, fused CPU kernel), box scans, backend choice."""

from __future__ import annotations

import importlib

import pytest
import torch

from lags.ops import gaussian_splat
from lags.ops.cpu_kernels import BACKEND_ENV, load_splat_kernel, resolve_backend
from lags.ops.gaussian_splat import (
    cube_footprint,
    gaussian_precision,
    pdf_weight_scale,
    splat_footprints,
    splat_with_footprints,
    tight_footprint,
)

from .test_gaussian_splat import GRID_MIN, SHAPE, VOXEL, dense_reference, random_gaussians

F64 = torch.float64
ISO_VOXEL = (0.3, 0.3, 0.3)
# lags.ops re-exports the function under the module's name, hence import_module.
splat_module = importlib.import_module('lags.ops.gaussian_splat')
kernels_module = importlib.import_module('lags.ops.cpu_kernels')


def _outputs_and_grads(fn, inputs, seed=0):
    """occ, feat and the five input gradients of a fixed random linear loss."""
    leaves = [t.clone().requires_grad_() for t in inputs]
    occ, feat = fn(*leaves)
    gen = torch.Generator().manual_seed(seed)
    w_occ = torch.randn(occ.shape, generator=gen, dtype=occ.dtype)
    w_feat = torch.randn(feat.shape, generator=gen, dtype=feat.dtype)
    grads = torch.autograd.grad((occ * w_occ).sum() + (feat * w_feat).sum(), leaves)
    return (occ.detach(), feat.detach(), *grads)


def _splat_with_boxes(cube, box_scan, backend, cutoff=3.0):
    """A splat with a cutoff over the ellipsoid's tight boxes, or over the release's cubes,
    through splat_with_footprints (the isotropic-voxel grid: there the cube holds the ellipsoid)."""

    def fn(means, scales, rotations, opacities, features):
        gmin, vsize = torch.tensor(GRID_MIN, dtype=F64), torch.tensor(ISO_VOXEL, dtype=F64)
        precision, cov_diag = gaussian_precision(scales, rotations)
        with torch.no_grad():
            if cube:
                lo, size = cube_footprint(means, scales, gmin, vsize, SHAPE)[:2]
            else:
                lo, size = tight_footprint(means, cov_diag, gmin, vsize, SHAPE, cutoff)
        return splat_with_footprints(
            means, precision, pdf_weight_scale(opacities, scales), features, lo, size, gmin, vsize, SHAPE,
            cutoff, box_scan=box_scan, backend=backend,
        )  # fmt: skip

    return fn


@pytest.fixture(scope='module', autouse=True)
def _kernel_built():
    load_splat_kernel(required=True)


@pytest.mark.parametrize('channels', [1, 37, 70])  # below, between and above multiples of the SIMD lanes
def test_fused_kernel_equals_torch_engine_and_reference(channels):
    inputs = random_gaussians(2, 16, channels, seed=20)
    ours = _outputs_and_grads(lambda *a: gaussian_splat(*a, GRID_MIN, VOXEL, SHAPE, backend='cpp'), inputs)
    torch_path = _outputs_and_grads(
        lambda *a: gaussian_splat(*a, GRID_MIN, VOXEL, SHAPE, backend='torch'), inputs
    )
    reference = _outputs_and_grads(lambda *a: dense_reference(*a, GRID_MIN, VOXEL, SHAPE), inputs)
    for name, a, b, ref in zip(
        ('occ', 'feat', 'means', 'scales', 'rot', 'opac', 'feat_in'), ours, torch_path, reference
    ):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-11, msg=f'{name}: fused vs torch')
        torch.testing.assert_close(a, ref, rtol=1e-8, atol=1e-10, msg=f'{name}: fused vs dense reference')


@pytest.mark.parametrize('backend', ['torch', 'cpp'])
@pytest.mark.parametrize('cube', [False, True])
def test_box_scan_equals_column_intervals(backend, cube):
    """With a cutoff, testing every voxel of a box (tight or cube) selects exactly the pairs of the
    column solve (isotropic voxels: the cube of radius ceil(3 s_max / voxel) holds the 3-sigma
    ellipsoid, also for a Gaussian outside the grid)."""
    inputs = random_gaussians(1, 12, 3, seed=21)
    columns = _outputs_and_grads(_splat_with_boxes(cube=False, box_scan=False, backend=backend), inputs)
    scanned = _outputs_and_grads(_splat_with_boxes(cube=cube, box_scan=True, backend=backend), inputs)
    for a, b in zip(columns, scanned):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize('backend', ['torch', 'cpp'])
def test_cutoff_inside_the_cube_solves_columns_clipped_to_the_cube(backend):
    """cutoff with anisotropic voxels, where the release's cube (radius from max_a s_a / voxel_a)
    can cut the ellipsoid: the column solve (clipped to the box) equals a scan of the cube."""
    inputs = random_gaussians(1, 12, 3, seed=27)
    # Gaussian 0: long along its x axis (radius from 3 * 0.9 / 0.3 = 9 voxels), turned 90 degrees
    # about z, so it spans 3 * 0.9 / 0.25 = 10.8 voxels along y: the cube cuts it.
    inputs[0][0, 0] = torch.tensor([1.0, 1.5, 1.0], dtype=F64)
    inputs[1][0, 0] = torch.tensor([0.9, 0.1, 0.1], dtype=F64)
    inputs[2][0, 0] = torch.tensor([1.0, 0.0, 0.0, 1.0], dtype=F64)
    shape = (14, 26, 10)
    gmin, vsize = torch.tensor(GRID_MIN, dtype=F64), torch.tensor(VOXEL, dtype=F64)

    def scan(means, scales, rotations, opacities, features):
        precision, cov_diag = gaussian_precision(scales, rotations)
        lo, size = splat_footprints(means, scales, cov_diag, opacities, gmin, vsize, shape)[:2]
        return splat_with_footprints(
            means, precision, pdf_weight_scale(opacities, scales), features, lo, size, gmin, vsize, shape,
            3.0, box_scan=True, backend=backend,
        )  # fmt: skip

    ours = _outputs_and_grads(
        lambda *a: gaussian_splat(*a, GRID_MIN, VOXEL, shape, 3.0, backend=backend), inputs
    )
    for a, b in zip(ours, _outputs_and_grads(scan, inputs)):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
    reference = _outputs_and_grads(lambda *a: dense_reference(*a, GRID_MIN, VOXEL, shape, 3.0), inputs)
    for a, b in zip(ours, reference):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-10)
    # the cube does cut some ellipsoid here (else the test would not test the clipping)
    _, cov_diag = gaussian_precision(inputs[1], inputs[2])
    tight = tight_footprint(inputs[0], cov_diag, gmin, vsize, shape, 3.0)[1].prod(-1)
    cubes = splat_footprints(inputs[0], inputs[1], cov_diag, inputs[3], gmin, vsize, shape, 3.0)[1].prod(-1)
    assert (cubes < tight).any()


def test_fused_kernel_threads_agree():
    """Row slabs per thread and per-thread gradient partials: 1 and 2 threads give the same result."""
    inputs = random_gaussians(2, 20, 6, seed=22)

    def run(threads):
        previous = torch.get_num_threads()
        torch.set_num_threads(threads)
        try:
            return _outputs_and_grads(
                lambda *a: gaussian_splat(*a, GRID_MIN, VOXEL, SHAPE, backend='cpp'), inputs
            )
        finally:
            torch.set_num_threads(previous)

    for a, b in zip(run(1), run(2)):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-13)


def test_float32_fused_kernel_matches_reference():
    inputs64 = random_gaussians(1, 10, 3, seed=23)
    occ, feat = gaussian_splat(*[t.float() for t in inputs64], GRID_MIN, VOXEL, SHAPE, backend='cpp')
    ref_occ, ref_feat = dense_reference(*inputs64, GRID_MIN, VOXEL, SHAPE)
    assert occ.dtype == torch.float32
    torch.testing.assert_close(occ.double(), ref_occ, rtol=0, atol=1e-5)
    torch.testing.assert_close(feat.double(), ref_feat, rtol=0, atol=1e-4)


def test_backend_choice_and_errors(monkeypatch):
    monkeypatch.delenv(BACKEND_ENV, raising=False)
    assert resolve_backend(None) == 'auto'
    monkeypatch.setenv(BACKEND_ENV, 'torch')
    assert resolve_backend(None) == 'torch' and resolve_backend('cpp') == 'cpp'
    monkeypatch.setenv(BACKEND_ENV, 'cuda')
    with pytest.raises(ValueError, match=f'environment variable {BACKEND_ENV}.*cuda'):
        resolve_backend(None)
    inputs = random_gaussians(1, 3, 2, seed=24)
    with pytest.raises(ValueError, match="backend must be one of.*'triton'"):
        gaussian_splat(*inputs, GRID_MIN, VOXEL, SHAPE, backend='triton')


def test_auto_falls_back_to_torch_when_the_build_fails(monkeypatch):
    def failing_load(**kwargs):
        raise OSError('no compiler here')

    monkeypatch.setattr(kernels_module, '_cache', {})
    monkeypatch.setattr('torch.utils.cpp_extension.load', failing_load)
    inputs = random_gaussians(1, 6, 2, seed=25)
    expected = gaussian_splat(*inputs, GRID_MIN, VOXEL, SHAPE, backend='torch')
    with pytest.warns(RuntimeWarning, match='could not be built.*no compiler here'):
        got = gaussian_splat(*inputs, GRID_MIN, VOXEL, SHAPE, backend='auto')
    for a, b in zip(got, expected):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    with pytest.raises(RuntimeError, match='building the fused CPU splat kernel'):
        gaussian_splat(*inputs, GRID_MIN, VOXEL, SHAPE, backend='cpp')


def test_auto_uses_the_fused_kernel_on_cpu(monkeypatch):
    seen = []
    original = splat_module.build_plan

    def spy(*args, **kwargs):
        plan = original(*args, **kwargs)
        seen.append(plan.kernel)
        return plan

    monkeypatch.setattr(splat_module, 'build_plan', spy)
    monkeypatch.delenv(BACKEND_ENV, raising=False)
    gaussian_splat(*random_gaussians(1, 3, 2, seed=26), GRID_MIN, VOXEL, SHAPE)
    gaussian_splat(*random_gaussians(1, 3, 2, seed=26), GRID_MIN, VOXEL, SHAPE, backend='torch')
    assert seen[0] is load_splat_kernel() and seen[1] is None


def test_extension_name_follows_the_source_and_its_location(monkeypatch, tmp_path):
    """Another clone (same source elsewhere) or an edited source gets its own cached build."""
    name_of = kernels_module._extension_name_and_flags
    here = name_of()[0]
    copy = tmp_path / 'gaussian_splat_cpu.cpp'
    with open(kernels_module._SOURCE, 'rb') as f:
        source = f.read()
    copy.write_bytes(source)
    monkeypatch.setattr(kernels_module, '_SOURCE', str(copy))
    try:
        name_of.cache_clear()
        elsewhere = name_of()[0]
        copy.write_bytes(source + b'\n// edited\n')
        name_of.cache_clear()
        edited = name_of()[0]
    finally:
        name_of.cache_clear()  # recomputed from the real source once the patch is undone
    assert len({here, elsewhere, edited}) == 3
    assert all(n.startswith('lags_gaussian_splat_cpu_') for n in (here, elsewhere, edited))
