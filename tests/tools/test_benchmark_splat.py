"""tools/benchmark_splat.py: its variants compute what they claim, and the table runs."""

import importlib.util
import os.path as osp
import subprocess
import sys

import pytest
import torch

from lags.ops.gaussian_splat import tight_footprint
from tests.conftest import REPO_ROOT

SCRIPT = osp.join(REPO_ROOT, 'tools', 'benchmark_splat.py')


def _module():
    spec = importlib.util.spec_from_file_location('benchmark_splat', SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_linear_fit_recovers_an_affine_cost():
    fixed, slope, worst = _module().linear_fit([(1000, 0.5 + 2e-4 * 1000), (2000, 0.9), (4000, 1.3)])
    assert fixed == pytest.approx(0.5) and slope == pytest.approx(2e-4) and worst < 1e-12


def test_cube_boxes_contain_the_tight_boxes_and_the_variants_agree():
    bench = _module()
    means, scales, rotations = (t.detach() for t in bench.make_scene(64, 8, 1, 'cpu')[:3])
    gmin, vsize = torch.tensor(bench.GRID_MIN), torch.full((3,), bench.VOXEL)
    cov_diag = bench.gaussian_precision(scales, rotations)[1]
    lo_t, size_t = tight_footprint(means, cov_diag, gmin, vsize, bench.GRID_SHAPE, bench.CUTOFF)
    lo_c, size_c = bench.cube_footprint(means, scales, gmin, vsize, bench.GRID_SHAPE)[:2]
    nonempty = size_t.prod(-1) > 0
    assert nonempty.sum() > 40
    # isotropic voxels, means inside the grid: the release's cube holds the 3-sigma ellipsoid's box
    assert (lo_c[nonempty] <= lo_t[nonempty]).all()
    assert (lo_c + size_c >= lo_t + size_t)[nonempty].all()
    assert (size_c.prod(-1) > size_t.prod(-1))[nonempty].float().mean() > 0.9  # the cube is looser
    # each variant on both engines, the cutoff's column solve vs a cube scan, float64: the same.
    assert bench.agreement('cpu', fine=24, coarse=4, channels=3) < 1e-10


def test_quick_table_runs():
    proc = subprocess.run(
        [sys.executable, SCRIPT, '--quick', '--skip-scaling', '--skip-wsa'],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = [line for line in proc.stdout.splitlines() if line.startswith(('release cube', 'cutoff 3'))]
    assert len(rows) == 4 and not any('failed' in row for row in rows), proc.stdout
    assert 'speed-up of gaussian_splat' in proc.stdout and 'release cube / cutoff 3' in proc.stdout
    agreement = float(proc.stdout.split('all five gradients): ')[1].split()[0])
    assert agreement < 1e-10
