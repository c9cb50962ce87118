"""Shared test helpers: paths, the shared fixtures folder, CLI runner."""

from __future__ import annotations

import os
import os.path as osp
import subprocess
import sys

import pytest

REPO_ROOT = osp.dirname(osp.dirname(osp.abspath(__file__)))
SHARED_DATA = osp.join(osp.dirname(REPO_ROOT), 'shared', 'data')
NUSCENES_DEMO = osp.join(SHARED_DATA, 'nuscenes-demo')


@pytest.fixture
def nuscenes_demo_dir() -> str:
    """The real nuScenes keyframe of ../shared/data/nuscenes-demo (skips where it is absent)."""
    if not osp.isdir(NUSCENES_DEMO):
        pytest.skip(f'shared fixture folder {NUSCENES_DEMO} is absent (a user clone has no ../shared)')
    return NUSCENES_DEMO


def run_cli(args: list[str], *, extra_pythonpath: list[str] = (), timeout: float = 600, env=None, cwd=None):
    """Runs a command with this interpreter's environment on CPU; fails the test with its output."""
    full_env = dict(os.environ if env is None else env)
    full_env['CUDA_VISIBLE_DEVICES'] = '-1'
    paths = [*extra_pythonpath, full_env.get('PYTHONPATH', '')]
    full_env['PYTHONPATH'] = os.pathsep.join(p for p in paths if p)
    proc = subprocess.run(
        args, cwd=cwd or REPO_ROOT, env=full_env, capture_output=True, text=True, timeout=timeout
    )
    if proc.returncode != 0:
        pytest.fail(
            f'command failed ({proc.returncode}): {" ".join(args)}\n--- stdout ---\n{proc.stdout[-6000:]}'
            f'\n--- stderr ---\n{proc.stderr[-6000:]}'
        )
    return proc


PYTHON = sys.executable


# --- devices: 'cpu' everywhere, 'cuda' where a GPU is present (marked `gpu`) ----------------------


def cuda_available() -> bool:
    """True where torch sees a CUDA device (``make test`` sets CUDA_VISIBLE_DEVICES=-1: False)."""
    import torch

    return torch.cuda.is_available()


GPU_SKIP_REASON = 'needs CUDA (torch.cuda.is_available() is False)'


def device_params(*, cpu: bool = True, cuda: bool = True) -> list:
    """Values for ``@pytest.mark.parametrize('device', device_params())``, as mmcv's op tests do.

    ``'cpu'`` runs everywhere; ``'cuda'`` carries the ``gpu`` marker (``pytest -m gpu`` selects it)
    and is skipped where no GPU is visible.
    """
    params = [pytest.param('cpu', id='cpu')] if cpu else []
    if cuda:
        params.append(
            pytest.param(
                'cuda',
                id='cuda',
                marks=(pytest.mark.gpu, pytest.mark.skipif(not cuda_available(), reason=GPU_SKIP_REASON)),
            )
        )
    return params


def pytest_collection_modifyitems(config, items):
    """Every test marked ``gpu`` (directly or through :func:`device_params`) skips without CUDA."""
    gpu_items = [item for item in items if item.get_closest_marker('gpu') is not None]
    if gpu_items and not cuda_available():
        skip = pytest.mark.skip(reason=GPU_SKIP_REASON)
        for item in gpu_items:
            item.add_marker(skip)
