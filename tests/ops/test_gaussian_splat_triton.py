"""The Triton engine of gaussian_splat, run on CPU tensors by Triton's interpreter.

Triton reads ``TRITON_INTERPRET`` when it (and its standard library) is first imported, and a
process-wide ``TRITON_INTERPRET=1`` would change what ``backend='triton'`` does for every other test.
So without it this module's checks run in one subprocess with ``TRITON_INTERPRET=1``
(``test_interpreter_checks``); run as ``TRITON_INTERPRET=1 pytest tests/ops/test_gaussian_splat_triton.py``
they run directly. Without triton installed the module is skipped.
"""

from __future__ import annotations

import importlib
import os
import subprocess
import sys

import pytest
import torch

from lags.ops import gaussian_splat
from lags.ops.cpu_kernels import BACKEND_ENV
from lags.ops.gaussian_splat import (
    gaussian_precision,
    pdf_weight_scale,
    splat_footprints,
    splat_with_footprints,
    tight_footprint,
)
from lags.ops.splat_io import SplatInputs
from tests.conftest import REPO_ROOT

from .test_gaussian_splat import GRID_MIN, SHAPE, VOXEL, dense_reference, random_gaussians

pytest.importorskip('triton')

from lags.ops import triton as triton_engine
from lags.ops.triton import INTERPRET_ENV, build_brick_plan, interpreter_enabled

F64 = torch.float64
splat_module = importlib.import_module('lags.ops.gaussian_splat')
SMALL_BRICK = (2, 2, 2)  # many bricks, partial ones at the grid's far faces
#: The checks below need the interpreter; in a process without it they run in the subprocess.
interpreted = pytest.mark.skipif(not interpreter_enabled(), reason='runs in test_interpreter_checks')


@pytest.mark.skipif(interpreter_enabled(), reason='already running under the interpreter')
def test_interpreter_checks():
    env = dict(os.environ, **{INTERPRET_ENV: '1'})
    proc = subprocess.run(
        [sys.executable, '-m', 'pytest', '-q', '-p', 'no:cacheprovider', os.path.abspath(__file__)],
        cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-6000:] + proc.stderr[-2000:]
    assert ' passed' in proc.stdout and 'skipped' not in proc.stdout.replace('1 skipped', ''), proc.stdout


@interpreted
def test_kernels_run_in_the_interpreter():
    kernels = importlib.import_module('lags.ops.triton.kernels')
    assert not isinstance(kernels.splat_forward_kernel, importlib.import_module('triton').runtime.JITFunction)


def _triton(brick=None):
    """gaussian_splat's computation on the Triton engine, with an optional brick shape."""

    def fn(means, scales, rotations, opacities, features, grid_min, voxel_size, grid_shape, cutoff=None):
        if brick is None:
            return gaussian_splat(
                means, scales, rotations, opacities, features, grid_min, voxel_size, grid_shape, cutoff,
                backend='triton',
            )  # fmt: skip
        dtype = torch.float64 if means.dtype == F64 else torch.float32
        gmin, vsize = torch.tensor(grid_min, dtype=dtype), torch.tensor(voxel_size, dtype=dtype)
        precision, cov_diag = gaussian_precision(scales, rotations)
        with torch.no_grad():
            lo, size = splat_footprints(means, scales, cov_diag, opacities, gmin, vsize, grid_shape, cutoff)[
                :2
            ]
        weight_scale = pdf_weight_scale(opacities, scales)
        inputs = SplatInputs(
            means, precision, weight_scale, features, lo, size, gmin, vsize, grid_shape, cutoff
        )
        return triton_engine.splat_triton(inputs, brick=brick)[:2]

    return fn


def _torch_engine(*args, **kwargs):
    return gaussian_splat(*args, **kwargs, backend='torch')


def _outputs_and_grads(fn, inputs, seed=0, grid_shape=SHAPE):
    """occ, feat and the five input gradients of a fixed random linear loss."""
    leaves = [t.clone().requires_grad_() for t in inputs]
    occ, feat = fn(*leaves, GRID_MIN, VOXEL, grid_shape)
    gen = torch.Generator().manual_seed(seed)
    w_occ = torch.randn(occ.shape, generator=gen, dtype=F64).to(occ.dtype)
    w_feat = torch.randn(feat.shape, generator=gen, dtype=F64).to(feat.dtype)
    grads = torch.autograd.grad((occ * w_occ).sum() + (feat * w_feat).sum(), leaves)
    return (occ.detach(), feat.detach(), *grads)


NAMES = ('occ', 'feat', 'means', 'scales', 'rotations', 'opacities', 'features')


def _degenerate_inputs(bsz, num, channels, seed):
    """Random Gaussians plus one wholly outside the grid, zero opacities and a mean on a voxel centre."""
    inputs = random_gaussians(bsz, num, channels, seed=seed)
    inputs[0][0, 0] = torch.tensor([-3.0, 5.0, 9.0], dtype=F64)  # cube at the clamped corner voxel
    inputs[3][0, 1:3] = 0.0  # zero opacity: dropped
    centre = torch.tensor(GRID_MIN, dtype=F64) + (
        torch.tensor([3.0, 2.0, 2.0], dtype=F64) + 0.5
    ) * torch.tensor(VOXEL, dtype=F64)
    inputs[0][-1, 3] = centre  # g = 1 at that voxel: an exact zero factor of eq. (1)
    inputs[0][-1, 4] = centre + 0.05  # overlapping it
    return inputs


@interpreted
@pytest.mark.parametrize(
    ('brick', 'channels'),
    [(None, 5), (SMALL_BRICK, 5), ((4, 4, 4), 40)],  # 40 channels: two channel blocks of 32
)
def test_matches_torch_engine_and_dense_reference_float64(brick, channels):
    inputs = _degenerate_inputs(2, 12, channels, seed=30)
    ours = _outputs_and_grads(_triton(brick), inputs)
    torch_path = _outputs_and_grads(_torch_engine, inputs)
    reference = _outputs_and_grads(dense_reference, inputs)
    assert ours[0].dtype == F64 and ours[1].shape == (2, channels, *SHAPE)
    for name, a, b, ref in zip(NAMES, ours, torch_path, reference):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-11, msg=f'{name}: triton vs torch engine')
        torch.testing.assert_close(a, ref, rtol=1e-8, atol=1e-10, msg=f'{name}: triton vs dense reference')
        assert ref.abs().max() > 1e-3, name  # nothing trivially zero
    occ = reference[0]
    assert (occ == 1).any()  # the exact zero factor is present (unreached voxels: the test below)


@interpreted
def test_zero_opacity_and_unreached_voxels():
    inputs = random_gaussians(1, 6, 3, seed=31)
    inputs[3].zero_()
    occ, feat = gaussian_splat(*inputs, GRID_MIN, VOXEL, SHAPE, backend='triton')
    assert torch.equal(occ, torch.zeros_like(occ)) and torch.equal(feat, torch.zeros_like(feat))  # dropped
    big = tuple(3 * n for n in SHAPE)  # kept (threshold below 0): occupancy only; unreached voxels
    occ, feat = gaussian_splat(*inputs, GRID_MIN, VOXEL, big, backend='triton', opacity_threshold=-1.0)
    ref_occ, _ = dense_reference(*inputs, GRID_MIN, VOXEL, big, opacity_threshold=-1.0)
    torch.testing.assert_close(occ, ref_occ, rtol=0, atol=1e-12)
    assert (occ == 0).any() and (occ > 0).any() and torch.equal(feat, torch.zeros_like(feat))


@interpreted
@pytest.mark.parametrize('cutoff', [None, 2.0])
def test_cutoff_option_matches_the_reference(cutoff):
    inputs = _degenerate_inputs(1, 8, 3, seed=40)
    ours = _outputs_and_grads(lambda *a: _triton(SMALL_BRICK)(*a, cutoff=cutoff), inputs)
    reference = _outputs_and_grads(lambda *a: dense_reference(*a, cutoff=cutoff), inputs)
    for name, a, ref in zip(NAMES, ours, reference):
        torch.testing.assert_close(a, ref, rtol=1e-8, atol=1e-10, msg=f'{name}: cutoff {cutoff}')


@interpreted
@pytest.mark.parametrize('dtype', [torch.float64, torch.float32])
def test_release_splat_fixture(dtype):
    """The release's splat fixture (tests/parity/test_splat.py's checks) on the Triton engine."""
    from tests.parity.official import Fixture
    from tests.parity.test_splat import STAGE, check_volumes

    check_volumes(Fixture(STAGE), dtype, 'triton')


@interpreted
def test_zero_gaussians_and_zero_channels():
    empty = [t[:, :0] for t in random_gaussians(2, 3, 4, seed=32)]
    occ, feat = gaussian_splat(*empty, GRID_MIN, VOXEL, SHAPE, backend='triton')
    assert torch.equal(occ, torch.zeros(2, *SHAPE, dtype=F64)) and feat.shape == (2, 4, *SHAPE)
    assert torch.equal(feat, torch.zeros_like(feat))
    no_channels = random_gaussians(1, 5, 0, seed=33)
    occ, feat = gaussian_splat(*no_channels, GRID_MIN, VOXEL, SHAPE, backend='triton')
    ref_occ, _ = dense_reference(*no_channels, GRID_MIN, VOXEL, SHAPE)
    torch.testing.assert_close(occ, ref_occ, rtol=0, atol=1e-12)
    assert feat.shape == (1, 0, *SHAPE)


@interpreted
def test_gradcheck_float64():
    inputs = [t.requires_grad_() for t in random_gaussians(1, 3, 2, seed=34, spill=0.1)]
    shape = (4, 4, 3)
    assert torch.autograd.gradcheck(
        lambda *a: _triton(SMALL_BRICK)(*a, GRID_MIN, VOXEL, shape),
        inputs, eps=1e-6, atol=1e-5, rtol=1e-4, fast_mode=True,
    )  # fmt: skip


@interpreted
def test_float32_matches_reference_and_torch_engine():
    inputs64 = random_gaussians(2, 10, 3, seed=35)
    inputs32 = [t.float() for t in inputs64]
    ours = _outputs_and_grads(_triton(SMALL_BRICK), inputs32)
    torch_path = _outputs_and_grads(_torch_engine, inputs32)
    ref_occ, ref_feat = dense_reference(*inputs64, GRID_MIN, VOXEL, SHAPE)
    assert all(t.dtype == torch.float32 for t in ours)
    torch.testing.assert_close(ours[0].double(), ref_occ, rtol=0, atol=1e-5)
    torch.testing.assert_close(ours[1].double(), ref_feat, rtol=0, atol=1e-4)
    for name, a, b in zip(NAMES[2:], ours[2:], torch_path[2:]):
        scale = b.abs().max()
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4 * float(scale), msg=name)


@interpreted
def test_bf16_features_are_read_as_is_and_accumulated_in_float32(monkeypatch):
    inputs = random_gaussians(1, 8, 6, seed=36, dtype=torch.float32)
    inputs[4] = inputs[4].bfloat16()
    seen = []
    original = triton_engine.splat_triton

    def spy(splat_inputs, **kwargs):
        seen.append(splat_inputs.features.dtype)
        return original(splat_inputs, **kwargs)

    monkeypatch.setattr(triton_engine, 'splat_triton', spy)
    ours = _outputs_and_grads(_triton(), inputs)
    upcast = _outputs_and_grads(_torch_engine, [*inputs[:4], inputs[4].float()])
    assert seen == [torch.bfloat16]  # the kernel got the bf16 tensor, not an upcast copy
    assert ours[0].dtype == torch.float32 and ours[1].dtype == torch.float32
    assert ours[-1].dtype == torch.bfloat16  # the gradient of bf16 features is bf16
    for name, a, b in zip(NAMES, ours, upcast):
        b = b.to(a.dtype)
        rtol = 1e-2 if a.dtype == torch.bfloat16 else 1e-4
        torch.testing.assert_close(a, b, rtol=rtol, atol=rtol * float(b.abs().max().float()), msg=name)


@interpreted
def test_brick_plan_lists_exactly_the_touched_bricks():
    inputs = random_gaussians(2, 9, 1, seed=37)
    gmin, vsize = torch.tensor(GRID_MIN, dtype=F64), torch.tensor(VOXEL, dtype=F64)
    _, cov_diag = gaussian_precision(inputs[1], inputs[2])
    lo, size = tight_footprint(inputs[0], cov_diag, gmin, vsize, SHAPE, 3.0)
    plan = build_brick_plan(lo, size, 2, SHAPE, SMALL_BRICK)
    nbx, nby, nbz = plan.bricks_per_axis
    assert plan.bricks_per_axis == (4, 3, 3) and plan.num_bricks == 2 * 36
    expected = {k: [] for k in range(plan.num_bricks)}
    for flat, (first, extent) in enumerate(zip(lo.reshape(-1, 3).tolist(), size.reshape(-1, 3).tolist())):
        if min(extent) == 0:
            continue
        ranges = [range(f // 2, (f + e - 1) // 2 + 1) for f, e in zip(first, extent)]
        for bx in ranges[0]:
            for by in ranges[1]:
                for bz in ranges[2]:
                    expected[(flat // 9) * 36 + (bx * nby + by) * nbz + bz].append(flat)
    offsets, members = plan.offsets.tolist(), plan.members.tolist()
    assert {k: members[offsets[k] : offsets[k + 1]] for k in expected} == expected
    counts = torch.diff(plan.offsets)[plan.order.long()]
    assert sorted(plan.order.tolist()) == list(range(plan.num_bricks)) and (counts[:-1] >= counts[1:]).all()
    with pytest.raises(ValueError, match='powers of two'):
        build_brick_plan(lo, size, 2, SHAPE, (3, 2, 2))


@interpreted
def test_engine_choice(monkeypatch):
    cuda = torch.device('cuda')
    assert splat_module._engine('auto', cuda) == 'triton'
    assert splat_module._engine('auto', torch.device('cpu')) == 'auto'  # the CPU rules (cpp / torch)
    assert splat_module._engine('triton', torch.device('cpu')) == 'triton'  # interpreter set here
    monkeypatch.setenv(BACKEND_ENV, 'triton')
    inputs = random_gaussians(1, 4, 2, seed=38)
    for a, b in zip(
        gaussian_splat(*inputs, GRID_MIN, VOXEL, SHAPE), _triton()(*inputs, GRID_MIN, VOXEL, SHAPE)
    ):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    monkeypatch.setenv(INTERPRET_ENV, '0')
    with pytest.raises(
        ValueError, match=f"CPU tensors the backend must be one of.*'triton'.*{INTERPRET_ENV}=1"
    ):
        gaussian_splat(*inputs, GRID_MIN, VOXEL, SHAPE)
    monkeypatch.setattr(triton_engine, 'triton_available', lambda: False)
    triton_engine.warn_unavailable_once.cache_clear()
    with pytest.warns(RuntimeWarning, match='triton is not installed'):
        assert splat_module._engine('auto', cuda) == 'torch'
    with pytest.raises(RuntimeError, match="backend 'triton' needs the triton package"):
        splat_module._engine('triton', cuda)
    triton_engine.warn_unavailable_once.cache_clear()


@interpreted
def test_box_scan_argument_gives_the_same_result():
    inputs = random_gaussians(1, 6, 3, seed=39)
    gmin, vsize = torch.tensor(GRID_MIN, dtype=F64), torch.tensor(VOXEL, dtype=F64)
    precision, cov_diag = gaussian_precision(inputs[1], inputs[2])
    lo, size = tight_footprint(inputs[0], cov_diag, gmin, vsize, SHAPE, 3.0)
    args = (
        inputs[0],
        precision,
        pdf_weight_scale(inputs[3], inputs[1]),
        inputs[4],
        lo,
        size,
        gmin,
        vsize,
        SHAPE,
        3.0,
    )
    ours = splat_with_footprints(*args, box_scan=True, backend='triton')
    theirs = splat_with_footprints(*args, backend='torch')
    for a, b in zip(ours, theirs):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
