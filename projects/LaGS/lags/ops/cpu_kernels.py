"""Builds and loads the fused CPU kernels of ``lags.ops`` (``csrc/*.cpp``) on first use.

Why a JIT build: the kernels are small, CPU-only and must follow the installed torch's ABI; building
them with ``torch.utils.cpp_extension.load`` at first use (cached under ``TORCH_EXTENSIONS_DIR``,
default ``~/.cache/torch_extensions``, keyed by the source, its location and the CPU's instruction
set) keeps ``pip install`` free of a compile step, and ``make env`` builds them once up front. Where no
compiler is available the ops fall back to their pure-PyTorch paths (``LAGS_SPLAT_BACKEND``
selects: ``auto`` (default), ``cpp`` (build must succeed), ``torch`` or ``triton``, the GPU engine of
``lags/ops/triton``, which ``auto`` picks for CUDA tensors).
"""

from __future__ import annotations

import functools
import hashlib
import os
import os.path as osp
import platform
import shutil
import sysconfig
import threading
import warnings
from types import ModuleType

BACKEND_ENV = 'LAGS_SPLAT_BACKEND'
BACKENDS = ('auto', 'cpp', 'torch', 'triton')
_SOURCE = osp.join(osp.dirname(osp.abspath(__file__)), 'csrc', 'gaussian_splat_cpu.cpp')

_lock = threading.Lock()
_cache: dict[str, ModuleType | Exception] = {}


def _cpu_flags() -> list[str]:
    """The instruction-set flags of this CPU (Linux), empty where unknown."""
    try:
        with open('/proc/cpuinfo', encoding='utf-8') as f:
            for line in f:
                if line.startswith('flags'):
                    return sorted(set(line.split(':', 1)[1].split()))
    except OSError:
        pass
    return []


def _arch_flags() -> tuple[list[str], str]:
    """Compiler flags for this CPU and a tag naming them (part of the cached extension's name).

    ``-march=native`` only with a known x86-64 flag list, and the tag hashes that list, so a cache
    shared between machines of different CPUs never loads a kernel built for another instruction set.
    """
    flags = _cpu_flags()
    if platform.machine() in ('x86_64', 'AMD64') and 'avx2' in flags:
        digest = hashlib.sha1(' '.join(flags).encode()).hexdigest()[:10]
        return ['-march=native'], f'native_{digest}'
    return [], 'generic'


@functools.cache
def _extension_name_and_flags() -> tuple[str, tuple[str, ...]]:
    """Cached extension name (CPU tag + digest of the source and its location) and compiler flags.

    The location is part of the name because the build files name the source by path: two clones
    sharing one cache would otherwise rebuild the kernel each time the other one had loaded it.
    """
    arch, tag = _arch_flags()
    digest = hashlib.sha1(_SOURCE.encode())
    with open(_SOURCE, 'rb') as f:
        digest.update(f.read())
    return f'lags_gaussian_splat_cpu_{tag}_{digest.hexdigest()[:10]}', tuple(arch)


def _put_ninja_on_path() -> None:
    """torch's builder calls ``ninja`` from PATH; a venv run without activation has it beside python."""
    scripts = sysconfig.get_path('scripts')
    if shutil.which('ninja') is None and scripts and shutil.which('ninja', path=scripts):
        os.environ['PATH'] = scripts + os.pathsep + os.environ.get('PATH', '')


def resolve_backend(backend: str | None) -> str:
    """``backend`` or, if None, the ``LAGS_SPLAT_BACKEND`` environment variable (default ``auto``)."""
    value = backend if backend is not None else os.environ.get(BACKEND_ENV, 'auto')
    if value not in BACKENDS:
        source = 'backend' if backend is not None else f'environment variable {BACKEND_ENV}'
        raise ValueError(f'gaussian_splat: {source} must be one of {BACKENDS}, got {value!r}')
    return value


def load_splat_kernel(required: bool = False, verbose: bool = False) -> ModuleType | None:
    """The compiled fused splat kernel (module with ``forward`` / ``backward``), built if needed.

    Returns None (after one warning per process) if it cannot be built, unless ``required``, in
    which case the build error is raised.
    """
    name, arch = _extension_name_and_flags()
    with _lock:
        if name not in _cache:
            try:
                from torch.utils.cpp_extension import load

                _put_ninja_on_path()

                _cache[name] = load(
                    name=name,
                    sources=[_SOURCE],
                    extra_cflags=['-O3', '-fopenmp', *arch],
                    extra_ldflags=['-fopenmp'],
                    verbose=verbose,
                )
            except Exception as exc:  # any build failure means: use the torch path
                _cache[name] = exc
                if not required:
                    warnings.warn(
                        f'lags.ops: the fused CPU splat kernel could not be built ({type(exc).__name__}: '
                        f'{str(exc).strip().splitlines()[-1] if str(exc).strip() else exc!r}); using the '
                        f'pure-PyTorch path. Set {BACKEND_ENV}=torch to silence this.',
                        RuntimeWarning,
                        stacklevel=2,
                    )
        result = _cache[name]
    if isinstance(result, Exception):
        if required:
            raise RuntimeError(
                f'lags.ops: building the fused CPU splat kernel from {_SOURCE} failed'
            ) from result
        return None
    return result
