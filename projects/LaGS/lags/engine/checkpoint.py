"""Checkpoint loading that works on torch >= 2.6 without any environment variable.

torch 2.6 switched ``torch.load`` to ``weights_only=True``. mmengine 0.10.7 checkpoints hold
non-tensor objects (``HistoryBuffer``, numpy scalars, the config's ``meta``), so ``--resume``,
``load_from`` and ``mim test --checkpoint`` fail with "Weights only load failed ... Unsupported
global". Allow-listing globals one by one does not help: the message log needs ``getattr``
itself, which defeats the purpose of ``weights_only``. We therefore re-register mmengine's
local-path scheme with a loader that passes ``weights_only=False``.

Security note: this trusts the local checkpoint files you point the runner at, exactly as
torch < 2.6 and mmengine did. Do not load checkpoints from untrusted sources.
"""

from __future__ import annotations

import os.path as osp
import re
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from mmengine.runner.checkpoint import CheckpointLoader

from .nonfinite import list_names

#: Keys of a ``load_from_partial`` config dict (see :func:`partial_load_policy`).
PARTIAL_LOAD_KEYS = ('allow_missing', 'allow_unexpected', 'allow_all')
#: Names listed per category in a checkpoint-fit message before "... and N more": the whole
#: list of a mismatched 500-tensor model would bury the message.
MAX_LISTED_KEYS = 20


class CheckpointReadError(RuntimeError):
    """A checkpoint file exists but cannot be read or is not a checkpoint; names the file."""


class CheckpointMismatchError(RuntimeError):
    """A checkpoint's keys or shapes do not fit the model and a partial load was not allowed."""


def load_local_checkpoint(filename: str, map_location: Any = None) -> dict:
    """Loads a checkpoint from a local path (mmengine's ``''`` scheme), trusting the file.

    Raises:
        FileNotFoundError: the file does not exist (named).
        CheckpointReadError: it exists but ``torch.load`` fails (truncated, not a checkpoint...).
    """
    filename = osp.expanduser(filename)
    if not osp.isfile(filename):
        raise FileNotFoundError(f'checkpoint file {filename!r} does not exist')
    try:
        return torch.load(filename, map_location=map_location, weights_only=False)
    except Exception as exc:
        raise CheckpointReadError(
            f'checkpoint file {filename!r} cannot be read ({type(exc).__name__}: {exc}); '
            'it may be truncated or not a torch checkpoint'
        ) from exc


@dataclass
class CheckpointFit:
    """How a checkpoint's state dict fits a model's.

    Attributes:
        missing: model keys absent from the checkpoint (they keep their initial values).
        unexpected: checkpoint keys the model does not have (ignored).
        shape_mismatches: ``(key, checkpoint shape, model shape)`` for keys in both.
    """

    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    shape_mismatches: list[tuple[str, tuple[int, ...], tuple[int, ...]]] = field(default_factory=list)

    @property
    def exact(self) -> bool:
        """True when every key and every shape matches."""
        return not (self.missing or self.unexpected or self.shape_mismatches)

    def describe(self) -> str:
        """One line per category that is not empty, keys listed (at most ``MAX_LISTED_KEYS``)."""
        lines = []
        if self.missing:
            lines.append(
                f'  missing keys (in the model, not in the checkpoint; {len(self.missing)}): '
                f'{list_names(self.missing, MAX_LISTED_KEYS)}'
            )
        if self.unexpected:
            lines.append(
                f'  unexpected keys (in the checkpoint, not in the model; {len(self.unexpected)}): '
                f'{list_names(self.unexpected, MAX_LISTED_KEYS)}'
            )
        if self.shape_mismatches:
            shapes = [f'{k}: checkpoint {tuple(c)} vs model {tuple(m)}' for k, c, m in self.shape_mismatches]
            lines.append(f'  shape mismatches ({len(shapes)}): {list_names(shapes, MAX_LISTED_KEYS)}')
        return '\n'.join(lines)


def checkpoint_state_dict(checkpoint: Any, filename: str, revise_keys: Sequence = ()) -> OrderedDict:
    """The model state dict of a loaded checkpoint, with mmengine's ``revise_keys`` applied.

    Args:
        checkpoint: what ``torch.load`` returned: ``{'state_dict': {...}, ...}`` or a bare state dict.
        filename: named in the error.
        revise_keys: ``(pattern, replacement)`` regex pairs (mmengine strips ``^module.``).
    Raises:
        CheckpointReadError: the file does not hold a ``{str: tensor}`` state dict.
    """
    if not isinstance(checkpoint, Mapping):
        raise CheckpointReadError(
            f'checkpoint file {filename!r} holds a {type(checkpoint).__name__}, not a checkpoint dict'
        )
    state_dict = checkpoint.get('state_dict', checkpoint)
    if not isinstance(state_dict, Mapping) or not all(
        isinstance(k, str) and torch.is_tensor(v) for k, v in state_dict.items()
    ):
        raise CheckpointReadError(
            f"checkpoint file {filename!r} has no state dict of tensors (expected a 'state_dict' "
            f'entry or a bare {{name: tensor}} dict; top-level keys: {list_names(map(str, checkpoint))})'
        )
    revised = OrderedDict(state_dict.items())
    for pattern, replacement in revise_keys:
        revised = OrderedDict((re.sub(pattern, replacement, k), v) for k, v in revised.items())
    # torch's per-module version info (e.g. BatchNorm's), read by Module._load_from_state_dict.
    revised._metadata = getattr(state_dict, '_metadata', OrderedDict())
    return revised


def checkpoint_fit(
    model_state: Mapping[str, torch.Tensor], ckpt_state: Mapping[str, torch.Tensor]
) -> CheckpointFit:
    """Compares a checkpoint's state dict with the model's (``model.state_dict()``), key by key.

    Args:
        model_state / ckpt_state: ``{key: tensor}``; only key sets and tensor shapes are compared.
    """
    fit = CheckpointFit()
    fit.missing = [k for k in model_state if k not in ckpt_state]
    fit.unexpected = [k for k in ckpt_state if k not in model_state]
    for key, value in ckpt_state.items():
        if key in model_state and tuple(value.shape) != tuple(model_state[key].shape):
            fit.shape_mismatches.append((key, tuple(value.shape), tuple(model_state[key].shape)))
    return fit


@dataclass(frozen=True)
class PartialLoadPolicy:
    """What a checkpoint may lack or add relative to the model (built by :func:`partial_load_policy`).

    Attributes:
        allow_missing: prefixes of model keys that may be absent (they start fresh).
        allow_unexpected: prefixes of checkpoint keys the model may lack (they are ignored, e.g. the
            refiner of stage-2 weights a Per-Frame model decodes without).
        allow_all: any missing / unexpected key and any shape mismatch is allowed (and logged).
    """

    allow_missing: tuple[str, ...] = ()
    allow_unexpected: tuple[str, ...] = ()
    allow_all: bool = False


def partial_load_policy(cfg_value: Any) -> PartialLoadPolicy:
    """Parses the config key ``load_from_partial``.

    Args:
        cfg_value: ``None`` (strict: every key and shape must match), or a dict with
            ``allow_missing=('refiner.', ...)`` (model-key prefixes that may be missing, e.g.
            stage 2 from a stage-1 checkpoint) and / or ``allow_all=True``
            (``--allow-partial-load``).
    Raises:
        ValueError: an unknown key or a wrongly typed value, named.
    """
    if cfg_value is None:
        return PartialLoadPolicy()
    if not isinstance(cfg_value, Mapping):
        raise ValueError(f'load_from_partial must be None or a dict, got {cfg_value!r}')
    unknown = sorted(set(cfg_value) - set(PARTIAL_LOAD_KEYS))
    if unknown:
        raise ValueError(f'load_from_partial has unknown key(s) {unknown}; known: {list(PARTIAL_LOAD_KEYS)}')
    allowed = {}
    for key, what in (('allow_missing', 'model'), ('allow_unexpected', 'checkpoint')):
        prefixes = cfg_value.get(key, ())
        if isinstance(prefixes, str):
            prefixes = (prefixes,)
        if not isinstance(prefixes, Sequence) or not all(isinstance(p, str) and p for p in prefixes):
            raise ValueError(
                f'load_from_partial.{key} must be non-empty {what}-key prefixes, got {prefixes!r}'
            )
        allowed[key] = tuple(prefixes)
    allow_all = cfg_value.get('allow_all', False)
    if not isinstance(allow_all, bool):
        raise ValueError(f'load_from_partial.allow_all must be True or False, got {allow_all!r}')
    return PartialLoadPolicy(**allowed, allow_all=allow_all)


def _fresh_modules(keys: Sequence[str], prefixes: Sequence[str]) -> str:
    counts: dict[str, int] = {}
    for key in keys:
        group = next((p.rstrip('.') for p in prefixes if key.startswith(p)), key.split('.', 1)[0])
        counts[group] = counts.get(group, 0) + 1
    return ', '.join(f'{group} ({n} tensors)' for group, n in counts.items())


def enforce_checkpoint_fit(fit: CheckpointFit, policy: PartialLoadPolicy, filename: str) -> str | None:
    """Refuses a checkpoint that does not fit unless ``policy`` allows the difference.

    Args:
        fit: from :func:`checkpoint_fit`.
        policy: from :func:`partial_load_policy`.
        filename: the checkpoint, named in the messages.
    Returns:
        ``None`` for an exact fit, else the message to log for an allowed partial load (it names
        the modules that start fresh).
    Raises:
        CheckpointMismatchError: the difference is not allowed; every category is listed.
    """
    if fit.exact:
        return None
    fresh = [k for k in fit.missing if k.startswith(policy.allow_missing)] if policy.allow_missing else []
    refused = CheckpointFit(
        missing=[k for k in fit.missing if k not in set(fresh)],
        unexpected=[
            k
            for k in fit.unexpected
            if not (policy.allow_unexpected and k.startswith(policy.allow_unexpected))
        ],
        shape_mismatches=fit.shape_mismatches,
    )
    if not policy.allow_all and not refused.exact:
        allowed = f' (allowed missing prefixes: {list(policy.allow_missing)})' if policy.allow_missing else ''
        raise CheckpointMismatchError(
            f'checkpoint {filename!r} does not fit the model{allowed}:\n{refused.describe()}\n'
            'Refusing a partial load: pass --allow-partial-load (tools/train.py, tools/test.py) or set '
            'load_from_partial=dict(allow_missing=(<model-key prefixes>,)) or dict(allow_all=True) '
            'in the config.'
        )
    lines = [f'partial load of checkpoint {filename!r}:']
    if fit.missing:
        fresh_modules = _fresh_modules(fit.missing, policy.allow_missing)
        lines.append(f'  modules that start fresh (missing from the checkpoint): {fresh_modules}')
    unused = [k for k in fit.unexpected if k not in set(refused.unexpected)]
    if unused:
        ignored = _fresh_modules(unused, policy.allow_unexpected)
        lines.append(f'  checkpoint modules the model does not use (ignored): {ignored}')
    if not refused.exact:
        lines.append(
            '  allowed by load_from_partial.allow_all / --allow-partial-load (tensors of another shape '
            'keep their initial values, unexpected keys are ignored):'
        )
        lines.append(refused.describe())
    return '\n'.join(lines)


def register_checkpoint_loader() -> None:
    """Makes mmengine load local checkpoints with :func:`load_local_checkpoint` (idempotent)."""
    CheckpointLoader.register_scheme(prefixes='', loader=load_local_checkpoint, force=True)
