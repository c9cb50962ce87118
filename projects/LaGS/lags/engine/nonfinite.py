"""Shared pieces of the non-finite training guard: the error, finiteness checks, the last checkpoint.

Used by the optimiser-wrapper guard (``optim_wrapper.py``), the hook that reports and stops
(``hooks/nonfinite_guard_hook.py``) and the checkpoint save path (``runner.py``).
"""

from __future__ import annotations

import os.path as osp
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import torch

#: How many offending tensor names an error message lists before "... and N more": enough to
#: see which modules are hit, short enough to stay one readable log record.
MAX_LISTED_NAMES = 8


class LaGSNonFiniteError(RuntimeError):
    """Training produced (or was about to write) NaN / inf values; the message says where."""


def is_finite_tensor(tensor: torch.Tensor) -> bool:
    """True when every element of ``tensor`` is finite (non-float tensors always are)."""
    if not (tensor.is_floating_point() or tensor.is_complex()):
        return True
    return bool(torch.isfinite(tensor).all())


def all_finite(tensors: Sequence[torch.Tensor]) -> torch.Tensor:
    """One boolean tensor (on the first tensor's device): every element of every tensor is finite.

    Uses the max-abs norm of each tensor, which is NaN / inf exactly when the tensor holds one
    (no overflow for huge finite values, unlike an L2 norm). No host synchronisation happens here.

    Args:
        tensors: floating-point tensors of any shape, possibly on different devices.
    Returns:
        a 0-d bool tensor; ``True`` for an empty sequence.
    """
    groups: dict[tuple[torch.device, torch.dtype], list[torch.Tensor]] = {}
    for t in tensors:
        if t.is_floating_point():
            groups.setdefault((t.device, t.dtype), []).append(t.detach())
    if not groups:
        return torch.tensor(True)
    device = next(iter(groups))[0]
    # One fused kernel per (device, dtype) group instead of one per tensor.
    norms = [n for group in groups.values() for n in torch._foreach_norm(group, float('inf'))]
    return torch.stack([n.to(device=device, dtype=torch.float32) for n in norms]).isfinite().all()


def nonfinite_keys(tree: Any, prefix: str = '') -> list[str]:
    """Dotted names of the floating-point tensors in a nested dict / list that hold NaN or inf.

    Args:
        tree: a state dict, an optimiser state dict or any nesting of mappings and sequences.
        prefix: prepended to every name (e.g. ``'state_dict'``).
    Returns:
        the names in traversal order, e.g. ``['state_dict.linear.weight', 'optimizer.state.0.exp_avg']``.
    """
    found: list[str] = []
    stack: list[tuple[str, Any]] = [(prefix, tree)]
    while stack:
        name, node = stack.pop()
        if torch.is_tensor(node):
            if not is_finite_tensor(node):
                found.append(name)
        elif isinstance(node, Mapping):
            stack.extend((_join(name, key), value) for key, value in reversed(list(node.items())))
        elif isinstance(node, (list, tuple)):
            stack.extend((_join(name, i), value) for i, value in reversed(list(enumerate(node))))
    return found


def _join(prefix: str, key: Any) -> str:
    return f'{prefix}.{key}' if prefix else str(key)


def list_names(names: Iterable[str], limit: int = MAX_LISTED_NAMES) -> str:
    """``'a, b, c'`` or ``'a, b, ... and 5 more'`` for at most ``limit`` names."""
    names = list(names)
    shown = ', '.join(names[:limit])
    return shown if len(names) <= limit else f'{shown}, ... and {len(names) - limit} more'


def last_good_checkpoint(work_dir: str | None) -> str:
    """The checkpoint that ``work_dir/last_checkpoint`` points at, or ``'none yet'``.

    The guard never lets a non-finite checkpoint be written, so whatever ``last_checkpoint``
    names is finite. A pointer to a file that no longer exists is reported as such.
    """
    if not work_dir:
        return 'none yet'
    pointer = osp.join(work_dir, 'last_checkpoint')
    if not osp.isfile(pointer):
        return 'none yet'
    with open(pointer) as f:
        path = f.read().strip()
    if not path:
        return 'none yet'
    return path if osp.isfile(path) else f'{path} (named by {pointer}, but the file is gone)'
