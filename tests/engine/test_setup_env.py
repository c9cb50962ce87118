"""`make env` (tools/setup_env.sh) fails early with a message that says what to do."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pytest

from tests.conftest import REPO_ROOT

SCRIPT = os.path.join(REPO_ROOT, 'tools', 'setup_env.sh')
# What the script itself calls before it reaches the compiler check.
TOOLS = (
    'bash',
    'sed',
    'cat',
    'sha256sum',
    'cut',
    'mkdir',
    'ls',
    'head',
    'flock',
    'dirname',
    'nproc',
    'mktemp',
    'rm',
    'tail',
    'basename',
)


def _run(env_overrides: dict, tmp_path) -> subprocess.CompletedProcess:
    env = {
        'HOME': str(tmp_path),
        'PATH': os.environ['PATH'],
        'VENV': str(tmp_path / 'venv'),
        'LAGS_CACHE_DIR': str(tmp_path / 'cache'),
        **env_overrides,
    }
    return subprocess.run(['bash', SCRIPT], env=env, capture_output=True, text=True, timeout=120)


def test_unsupported_python_is_named(tmp_path):
    fake = tmp_path / 'python3.9'
    fake.write_text('#!/bin/sh\ncase "$2" in *cp*) echo cp39;; *) echo "Python 3.9.0";; esac\n')
    fake.chmod(0o755)
    proc = _run({'PYTHON': str(fake)}, tmp_path)
    assert proc.returncode != 0
    assert 'unsupported Python 3.9.0' in proc.stderr and 'PYTHON=' in proc.stderr


def test_missing_interpreter_is_named(tmp_path):
    proc = _run({'PYTHON': 'no-such-python'}, tmp_path)
    assert proc.returncode != 0 and "no Python interpreter 'no-such-python'" in proc.stderr


def test_missing_compiler_is_named_before_building_mmcv(tmp_path):
    bin_dir = tmp_path / 'bin'
    bin_dir.mkdir()
    for tool in TOOLS:
        path = shutil.which(tool)
        assert path, tool
        os.symlink(path, bin_dir / tool)
    os.symlink(sys.executable, bin_dir / 'python3')
    proc = _run({'PATH': str(bin_dir), 'PYTHON': 'python3'}, tmp_path)  # empty cache, no gcc on PATH
    assert proc.returncode != 0
    assert 'needs a C++ compiler' in proc.stderr and 'build-essential' in proc.stderr
    assert not (tmp_path / 'venv').exists()  # nothing half-built was left behind


# --- the CUDA environment (requirements/lock-cuda.txt, LAGS_CUDA) --------------------------------

CUDA_LOCK = os.path.join(REPO_ROOT, 'requirements', 'lock-cuda.txt')


def _bare_path(tmp_path, extra_tools=()):
    """A PATH with only the script's own tools and python3 (no gcc, no nvidia-smi, no nvcc)."""
    bin_dir = tmp_path / 'bin'
    bin_dir.mkdir(exist_ok=True)
    for tool in (*TOOLS, 'tr', *extra_tools):
        path = shutil.which(tool)
        assert path, tool
        os.symlink(path, bin_dir / tool)
    os.symlink(sys.executable, bin_dir / 'python3')
    return bin_dir


def _fake_nvcc(tmp_path, release: str):
    home = tmp_path / f'cuda-{release}'
    (home / 'bin').mkdir(parents=True)
    nvcc = home / 'bin' / 'nvcc'
    nvcc.write_text(f'#!/bin/sh\necho "Cuda compilation tools, release {release}, V{release}.88"\n')
    nvcc.chmod(0o755)
    return home


def _cache_keys(tmp_path):
    return sorted(os.listdir(tmp_path / 'cache' / 'wheels'))


def _py_tag():
    return f'cp{sys.version_info[0]}{sys.version_info[1]}'


def test_cuda_lock_is_hash_pinned_and_matches_the_cpu_torch():
    with open(CUDA_LOCK) as f:
        text = f.read()
    requirements = [r for r in text.replace('\\\n', ' ').splitlines() if r.strip() and not r.startswith('#')]
    assert requirements
    for req in requirements:
        assert '==' in req and '--hash=sha256:' in req, req  # --require-hashes needs both
    with open(os.path.join(REPO_ROOT, 'requirements', 'lock.txt')) as f:
        cpu_torch = next(line.strip() for line in f if line.startswith('torch=='))
    assert any(req.split()[0] == cpu_torch for req in requirements), cpu_torch
    assert '# torch-cuda: 13.0' in text  # the cache key's CUDA version


def test_bad_lags_cuda_value_is_named(tmp_path):
    proc = _run({'LAGS_CUDA': 'yes'}, tmp_path)
    assert proc.returncode != 0 and "LAGS_CUDA must be 1, 0 or unset (auto), got 'yes'" in proc.stderr


def test_cuda_without_nvcc_says_what_still_works_and_keys_the_cache(tmp_path):
    if _py_tag() not in ('cp311', 'cp312'):
        pytest.skip('the CUDA lock has wheels for CPython 3.11 and 3.12 only')
    bin_dir = _bare_path(tmp_path)
    proc = _run({'PATH': str(bin_dir), 'PYTHON': 'python3', 'LAGS_CUDA': '1'}, tmp_path)
    assert proc.returncode != 0 and 'needs a C++ compiler' in proc.stderr  # stops before any build
    assert 'CUDA build without nvcc' in proc.stdout and 'lags.ops.msda' in proc.stdout
    assert _cache_keys(tmp_path) == [f'{_py_tag()}-torch2.13.0-cu130-cpuops']


def test_cuda_with_nvcc_keys_the_cache_by_cuda_version_and_arch(tmp_path):
    if _py_tag() not in ('cp311', 'cp312'):
        pytest.skip('the CUDA lock has wheels for CPython 3.11 and 3.12 only')
    bin_dir = _bare_path(tmp_path)
    home = _fake_nvcc(tmp_path, '13.0')
    env = {
        'PATH': str(bin_dir),
        'PYTHON': 'python3',
        'LAGS_CUDA': '1',
        'CUDA_HOME': str(home),
        'TORCH_CUDA_ARCH_LIST': '9.0;8.0+PTX',
    }
    proc = _run(env, tmp_path)
    assert proc.returncode != 0 and 'needs a C++ compiler' in proc.stderr
    assert 'mmcv ops for 9.0;8.0+PTX with nvcc 13.0' in proc.stdout
    assert _cache_keys(tmp_path) == [f'{_py_tag()}-torch2.13.0-cu130-sm90-80-PTX']


def test_cuda_major_mismatch_of_nvcc_is_named(tmp_path):
    if _py_tag() not in ('cp311', 'cp312'):
        pytest.skip('the CUDA lock has wheels for CPython 3.11 and 3.12 only')
    bin_dir = _bare_path(tmp_path)
    home = _fake_nvcc(tmp_path, '12.4')
    env = {
        'PATH': str(bin_dir),
        'PYTHON': 'python3',
        'LAGS_CUDA': '1',
        'CUDA_HOME': str(home),
        'TORCH_CUDA_ARCH_LIST': '9.0',
    }
    proc = _run(env, tmp_path)
    assert proc.returncode != 0
    assert 'is CUDA 12.4 but the pinned torch is built for CUDA 13.0' in proc.stderr
    assert not (tmp_path / 'venv').exists()


def test_cuda_lock_needs_python_311_or_312(tmp_path):
    fake = tmp_path / 'python3.10'
    fake.write_text(
        '#!/bin/sh\ncase "$2" in *cp*) echo cp310;; *import*) exit 0;; *) echo "Python 3.10.0";; esac\n'
    )
    fake.chmod(0o755)
    proc = _run({'PYTHON': str(fake), 'LAGS_CUDA': '1'}, tmp_path)
    assert proc.returncode != 0 and 'Python 3.11 and 3.12 only, not cp310' in proc.stderr


def test_cpu_key_is_unchanged_without_a_gpu(tmp_path):
    bin_dir = _bare_path(tmp_path)
    proc = _run({'PATH': str(bin_dir), 'PYTHON': 'python3'}, tmp_path)  # no nvidia-smi: auto -> CPU
    assert proc.returncode != 0 and 'needs a C++ compiler' in proc.stderr
    assert _cache_keys(tmp_path) == [f'{_py_tag()}-torch2.13.0']
