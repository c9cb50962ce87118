"""The Triton engine of ``gaussian_splat`` (CUDA; CPU tensors under ``TRITON_INTERPRET=1``).

``triton`` is imported lazily: this package imports without it, :func:`triton_available` says
whether the engine can run, and :func:`splat_triton` imports the kernels at its first call.
"""

from __future__ import annotations

import functools
import importlib.util
import os
import warnings

from .plan import BRICK_SHAPE, BrickPlan, build_brick_plan

#: Environment variable that makes Triton run kernels in its Python interpreter (CPU tensors too).
INTERPRET_ENV = 'TRITON_INTERPRET'


@functools.cache
def triton_available() -> bool:
    """Whether ``triton`` can be imported (it is not imported here)."""
    return importlib.util.find_spec('triton') is not None


def interpreter_enabled() -> bool:
    """Whether ``TRITON_INTERPRET`` asks for the interpreter (read at every call)."""
    return os.environ.get(INTERPRET_ENV, '0').strip().lower() in ('1', 'true', 'on', 'yes')


@functools.cache
def warn_unavailable_once() -> None:
    """One RuntimeWarning per process: CUDA tensors fall back to the chunked PyTorch path."""
    warnings.warn(
        'lags.ops: triton is not installed, so gaussian_splat runs CUDA tensors on the chunked PyTorch '
        'path (much slower); install triton or set LAGS_SPLAT_BACKEND=torch to silence this.',
        RuntimeWarning,
        stacklevel=3,
    )


def splat_triton(*args, **kwargs):
    """:func:`.function.splat_triton`, importing triton and the kernels at the first call."""
    from .function import splat_triton as run

    return run(*args, **kwargs)


__all__ = [
    'BRICK_SHAPE', 'BrickPlan', 'INTERPRET_ENV', 'build_brick_plan', 'interpreter_enabled', 'splat_triton',
    'triton_available', 'warn_unavailable_once',
]  # fmt: skip
