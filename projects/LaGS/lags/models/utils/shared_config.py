"""``inject_shared``: the one way values shared by several modules reach their sub-configs."""

from __future__ import annotations

import copy
import inspect

from mmdet3d.registry import MODELS
from torch import nn

from ...structures import GridSpec

#: Sentinel meaning "the module does not take this value": skip it instead of raising.
OPTIONAL_PREFIX = '?'


def _accepts(cls, key: str) -> bool:
    # A module without a constructor of its own inherits ``nn.Module.__init__(*args, **kwargs)``,
    # whose ``**kwargs`` takes no argument: it accepts nothing.
    if cls.__init__ in (object.__init__, nn.Module.__init__):
        return False
    params = inspect.signature(cls.__init__).parameters
    return key in params or any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())


def _equal(a, b) -> bool:
    if isinstance(a, GridSpec) or isinstance(b, GridSpec):  # a grid given as its config dict
        try:
            return GridSpec.coerce(a) == GridSpec.coerce(b)
        except (TypeError, ValueError):
            return False
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    try:
        return bool(a == b)
    except Exception:  # tensors and other objects without a boolean ==
        return a is b


def inject_shared(cfg: dict | None, default_type: str | None = None, **shared) -> dict:
    """A copy of the module config ``cfg`` with the ``shared`` values filled in.

    A shared value is one that several modules must agree on (``embed_dims``, the ``grid``, the
    decoder's classes). It is set where the config leaves it out; where the config gives it, the two
    must be equal, else a ``ValueError`` names the module type, the key and both values (a silent
    override would train a model other than the one the config describes).

    Keys are required by default: a module whose constructor does not take one raises a
    ``TypeError``, so a swapped-in module never silently misses a value. Prefix a key with ``?``
    (pass it as ``**{'?num_levels': 2}``) for values only some candidate modules take.

    Args:
        cfg: module config (not modified); None means ``dict(type=default_type)``.
        default_type: registry type used when ``cfg`` has no ``type``.
        **shared: the values to inject.

    Returns:
        dict: the completed config.
    """
    cfg = copy.deepcopy(dict(cfg or {}))
    if 'type' not in cfg:
        if default_type is None:
            raise ValueError(f'module config {cfg} has no "type"')
        cfg['type'] = default_type
    cls = MODELS.get(cfg['type']) if isinstance(cfg['type'], str) else cfg['type']
    if cls is None:
        raise KeyError(f'"{cfg["type"]}" is not registered in mmdet3d MODELS')
    name = cfg['type'] if isinstance(cfg['type'], str) else cls.__name__
    for raw_key, value in shared.items():
        optional = raw_key.startswith(OPTIONAL_PREFIX)
        key = raw_key[len(OPTIONAL_PREFIX) :] if optional else raw_key
        if not _accepts(cls, key):
            if optional:
                continue
            raise TypeError(f'{name} does not take the shared value {key!r}; its config is {cfg}')
        if key in cfg and not _equal(cfg[key], value):
            raise ValueError(
                f'{name}: {key}={cfg[key]!r} in its config conflicts with the shared value {value!r}; '
                f'remove {key!r} from the {name} config or change it where it is shared'
            )
        cfg[key] = value
    return cfg
