"""Checks of a loaded config and of its ``--cfg-options`` overrides, before anything is built or run.

mmengine's ``merge_from_dict`` accepts any key: a typo (``load_fromm=CKPT``) adds a key nobody reads
and the run goes on as if nothing was asked; a *variable* of the config files (``embed_dims = 64`` in
a base file, substituted into ``model.encoder.embed_dims`` ... when the file was read) changes in the
printed config and nowhere else. Hook arguments are only used at the hook's first call
(``CheckpointHook`` forwards unknown arguments to ``save_checkpoint``, so a typo fails after a
whole epoch). :func:`merge_cfg_options` refuses such overrides, naming the key and the nearest
existing ones; :func:`check_component_args` refuses hook and loop arguments their class does not
take, when the runner is built.

Allowed overrides: a key that exists (walking dicts and list indices), a new argument of a component
(a dict with ``type``, or a loop / runner section) whose class takes it, or a new top-level key the
runner reads (``experiment_name``, ``randomness`` ...).
"""

from __future__ import annotations

import difflib
import inspect
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

#: Top-level keys the project's runner / tools read besides ``mmengine.runner.Runner``'s arguments.
PROJECT_TOP_LEVEL_KEYS = (
    'runner_type',
    'load_from_partial',
    'find_unused_parameters',
    'default_scope',
    'custom_imports',
    'test_pipeline',
)
#: Keys of every component dict that no constructor sees (the registry / hook priority takes them).
BUILD_KEYS = ('type', '_scope_', 'priority')
#: The loop a typeless ``train_cfg`` / ``val_cfg`` / ``test_cfg`` builds (mmengine's defaults).
DEFAULT_LOOPS = {'val_cfg': 'ValLoop', 'test_cfg': 'TestLoop'}
#: Arguments a loop's constructor gets from the runner, not from its config section.
RUNNER_GIVEN_LOOP_ARGS = ('runner', 'dataloader', 'evaluator')
#: How many nearest keys a refusal lists.
MAX_SUGGESTIONS = 6


class ConfigOverrideError(ValueError):
    """An override or component argument that would be ignored or fail late (the message names it)."""


# ------------------------------------------------------------------ helpers
def _runner_keys() -> set[str]:
    from mmengine.runner import Runner

    names = set(inspect.signature(Runner.__init__).parameters) - {'self', 'cfg'}
    return names | set(PROJECT_TOP_LEVEL_KEYS) | {'experiment_name'}


def _leaf_paths(node: Any, prefix: str = '') -> Iterable[tuple[str, Any]]:
    """(dotted path, value) of every entry under ``node`` (dicts and lists walked)."""
    if isinstance(node, Mapping):
        for key, value in node.items():
            path = f'{prefix}{key}'
            yield path, value
            yield from _leaf_paths(value, path + '.')
    elif isinstance(node, (list, tuple)):
        for index, value in enumerate(node):
            path = f'{prefix}{index}'
            yield path, value
            yield from _leaf_paths(value, path + '.')


def _did_you_mean(word: str, candidates: Iterable[str], prefix: str = '') -> str:
    """``'; did you mean a / b?'`` naming the candidates nearest to ``word`` (each after ``prefix``),
    or ``''`` when none is near: the tail of every "no such key / argument" message."""
    pool = sorted(set(candidates))
    near = difflib.get_close_matches(word, pool, n=MAX_SUGGESTIONS, cutoff=0.6)
    near = near or difflib.get_close_matches(word, pool, n=MAX_SUGGESTIONS, cutoff=0.3)
    return f'; did you mean {" / ".join(prefix + n for n in near)}?' if near else ''


def _registries() -> list:
    from mmdet3d import registry as r

    names = (
        'MODELS',
        'HOOKS',
        'TRANSFORMS',
        'DATASETS',
        'METRICS',
        'LOOPS',
        'OPTIM_WRAPPERS',
        'OPTIMIZERS',
        'PARAM_SCHEDULERS',
        'DATA_SAMPLERS',
        'VISUALIZERS',
        'VISBACKENDS',
        'TASK_UTILS',
        'LOG_PROCESSORS',
    )
    return [getattr(r, n) for n in names if hasattr(r, n)]


def component_class(node: Mapping, registry=None) -> type | None:
    """The class a ``dict(type=...)`` builds (``registry`` first, then mmdet3d's), None if unknown."""
    kind = node.get('type')
    if isinstance(kind, type):
        return kind
    if not isinstance(kind, str):
        return None
    for reg in ([registry] if registry is not None else []) + _registries():
        try:
            found = reg.get(kind)
        except Exception:  # a registry that cannot import its location: try the next one
            found = None
        if found is not None:
            return found if isinstance(found, type) else None
    return None


def _takes(cls: type) -> tuple[set[str], bool]:
    """(named constructor arguments, whether it takes ``**kwargs``)."""
    params = inspect.signature(cls.__init__).parameters.values()
    named = {p.name for p in params if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)} - {'self'}
    return named, any(p.kind == p.VAR_KEYWORD for p in params)


def _hook_forwarded_args(cls: type, node: Mapping) -> set[str] | None:
    """The arguments a hook's ``**kwargs`` end in: ``CheckpointHook`` passes them to
    ``runner.save_checkpoint`` (at the first save), ``EMAHook`` to its ``ema_type`` model's
    constructor; None where they are not known (then any argument is accepted)."""
    from mmengine.hooks import CheckpointHook, EMAHook
    from mmengine.registry import MODELS
    from mmengine.runner import Runner

    if issubclass(cls, CheckpointHook):
        named = set(inspect.signature(Runner.save_checkpoint).parameters) - {'self'}
        return named - {'out_dir', 'filename', 'save_optimizer', 'save_param_scheduler', 'meta', 'by_epoch'}
    if issubclass(cls, EMAHook):
        default = inspect.signature(cls.__init__).parameters['ema_type'].default
        ema = component_class(dict(type=node.get('ema_type', default)), MODELS)
        if ema is None:
            return None
        accepted = _accepted_args(ema, is_hook=False)
        return None if accepted is None else accepted - {'model'}
    return None


def _accepted_args(cls: type, *, is_hook: bool, node: Mapping | None = None) -> set[str] | None:
    """Argument names a ``dict(type=cls, ...)`` may hold; None: any.

    A constructor with ``**kwargs`` is taken to pass them to its base class (mmengine / mmdet3d's
    habit): the bases' arguments are added, up the MRO, until a constructor without ``**kwargs``.
    One that reaches ``object`` still taking ``**kwargs`` accepts anything. A hook's ``**kwargs``
    end where :func:`_hook_forwarded_args` says."""
    named, var_kw = _takes(cls)
    if not var_kw:
        return named
    if is_hook:
        forwarded = _hook_forwarded_args(cls, node or {})
        return None if forwarded is None else named | forwarded
    for base in cls.__mro__[1:]:
        if base is object or '__init__' not in vars(base):
            continue
        more, var_kw = _takes(base)
        named |= more
        if not var_kw:
            return named
    return None


def _loop_class(section: str, node: Mapping) -> type | None:
    from mmengine.registry import LOOPS

    if 'type' in node:
        return component_class(node, LOOPS)
    if section == 'train_cfg':
        name = 'EpochBasedTrainLoop' if node.get('by_epoch', True) else 'IterBasedTrainLoop'
    else:
        name = DEFAULT_LOOPS.get(section)
    return None if name is None else LOOPS.get(name)


def _section_accepts(path: list[str], node: Mapping) -> tuple[set[str] | None, str] | None:
    """(accepted argument names or None for any, what builds them) of a dict ``node`` at ``path``,
    or None when the dict is plain data (only its existing keys can be overridden)."""
    top = path[0] if path else ''
    if len(path) == 1 and top in ('train_cfg', 'val_cfg', 'test_cfg'):
        cls = _loop_class(top, node)
        if cls is None:
            return None
        named, var_kw = _takes(cls)
        extra = {'by_epoch'} if top == 'train_cfg' else set()
        return (None if var_kw else (named - set(RUNNER_GIVEN_LOOP_ARGS)) | extra), cls.__name__
    if 'type' not in node:
        return None
    cls = component_class(node)
    if cls is None:
        return None, f'{node.get("type")!r} (not found in the registries: not checked)'
    is_hook = top in ('default_hooks', 'custom_hooks')
    accepted = _accepted_args(cls, is_hook=is_hook, node=node)
    return (None if accepted is None else accepted | set(BUILD_KEYS)), cls.__name__


# ------------------------------------------------------------------ overrides
def check_cfg_options(cfg: Any, options: Mapping[str, Any], source: str = 'the config') -> None:
    """Raises :class:`ConfigOverrideError` for an override that would be ignored (see the module).

    Args:
        cfg: the loaded ``mmengine.Config`` (before the overrides are merged).
        options: ``--cfg-options`` as ``DictAction`` parses them (dotted key -> value).
        source: the config file, for the messages.
    """
    runner_keys = _runner_keys()
    root = cfg._cfg_dict if hasattr(cfg, '_cfg_dict') else cfg
    for key in options:
        parts = str(key).split('.')
        top = parts[0]
        if top not in root:
            if top in runner_keys:
                continue  # a runner argument the config leaves at its default
            raise ConfigOverrideError(
                f'--cfg-options {key}: {source} has no key {top!r}, and the runner reads no such key, '
                'so the override would be ignored' + _did_you_mean(top, list(root) + sorted(runner_keys))
            )
        if top not in runner_keys:
            uses = [p for p, _ in _leaf_paths(root) if p.split('.')[-1] == top and '.' in p]
            if not uses:
                value = root[top]
                uses = [
                    p
                    for p, v in _leaf_paths(root)
                    if '.' in p and not isinstance(v, (Mapping, list, tuple)) and v == value
                ]
            raise ConfigOverrideError(
                f'--cfg-options {key}: {top!r} is a variable of {source} (or its base files), already '
                'substituted where the config uses it when the file was read, so the override would '
                'change nothing. Override the keys that use it'
                + (f', e.g. {", ".join(uses[:MAX_SUGGESTIONS])}' if uses else '')
                + ', or edit the config file'
            )
        _check_path(root, parts, key, source)


def _typeless_section_args(top: str) -> set[str] | None:
    """Argument names of a typeless top-level runner section, None where any key may be added."""
    from mmengine.runner import Runner

    if top == 'randomness':
        return set(inspect.signature(Runner.set_randomness).parameters) - {'self'}
    if top == 'auto_scale_lr':
        return {'enable', 'base_batch_size'}
    return None


def _check_path(root: Mapping, parts: Sequence[str], key: str, source: str) -> None:
    node: Any = root
    typed_above = False  # a dict with 'type' encloses ``node``: its constructor reads the plain dicts
    for depth, part in enumerate(parts):
        here = '.'.join(parts[:depth]) or '<top level>'
        if isinstance(node, (list, tuple)):
            if not part.isdigit() or int(part) >= len(node):
                raise ConfigOverrideError(
                    f'--cfg-options {key}: {here} is a list of {len(node)} entries in {source}; '
                    f'{part!r} is not an index of it (0 .. {len(node) - 1})'
                )
            node = node[int(part)]
            continue
        if not isinstance(node, Mapping):
            raise ConfigOverrideError(
                f'--cfg-options {key}: {here} is the value {node!r} in {source}, not a dict with a key '
                f'{part!r}'
            )
        if part in node:
            typed_above = typed_above or 'type' in node
            node = node[part]
            continue
        accepts = _section_accepts(list(parts[:depth]), node)
        if accepts is None and depth == 1:
            names = _typeless_section_args(parts[0])
            accepts = None if names is None else (names, parts[0])
        if accepts is None and (typed_above or depth == 1):
            # a plain dict a constructor reads (e.g. model.encoder.streams.fine, whose missing
            # 'sampler' the encoder fills in) or a runner section: a new key cannot be checked here
            return
        if accepts is not None:
            names, builder = accepts
            if names is None or part in names:
                return  # a new argument its constructor takes
            raise ConfigOverrideError(
                f'--cfg-options {key}: {here} ({builder}) takes no argument {part!r}'
                + _did_you_mean(part, set(names) | set(node))
            )
        raise ConfigOverrideError(
            f'--cfg-options {key}: {source} has no key {part!r} under {here}, so the override would be '
            'ignored' + _did_you_mean(part, node, prefix=f'{here}.')
        )


def merge_cfg_options(cfg: Any, options: Mapping[str, Any] | None, source: str = 'the config') -> Any:
    """:func:`check_cfg_options`, then ``cfg.merge_from_dict(options)``; returns ``cfg``."""
    if options:
        check_cfg_options(cfg, options, source)
        cfg.merge_from_dict(dict(options))
    return cfg


# ------------------------------------------------------------------ component arguments
def _hook_entries(cfg: Any) -> list[tuple[str, Mapping]]:
    entries = []
    for name, hook in (cfg.get('default_hooks') or {}).items():
        if isinstance(hook, Mapping):
            entries.append((f'default_hooks.{name}', hook))
    for index, hook in enumerate(cfg.get('custom_hooks') or []):
        if isinstance(hook, Mapping):
            entries.append((f'custom_hooks.{index}', hook))
    return entries


def check_component_args(cfg: Any, source: str = 'the config') -> None:
    """Refuses hook and loop arguments their class does not take (the runner would accept them
    and fail at first use), and a training length below one epoch / iteration.

    Raises:
        ConfigOverrideError: naming the config key, the class and the nearest argument names.
    """
    from mmengine.registry import HOOKS

    for where, hook in _hook_entries(cfg):
        cls = component_class(hook, HOOKS)
        if cls is None:
            continue  # an unknown type: the registry names it when the runner builds it
        accepted = _accepted_args(cls, is_hook=True, node=hook)
        if accepted is None:
            continue
        bad = [k for k in hook if k not in accepted and k not in BUILD_KEYS]
        if bad:
            raise ConfigOverrideError(
                f'{where} in {source}: {cls.__name__} takes no argument(s) {bad}'
                + _did_you_mean(bad[0], accepted)
                + ' (it would fail only when the hook first runs)'
            )
    for section in ('train_cfg', 'val_cfg', 'test_cfg'):
        node = cfg.get(section)
        if not isinstance(node, Mapping):
            continue
        accepts = _section_accepts([section], node)
        if accepts is None or accepts[0] is None:
            continue
        names, builder = accepts
        bad = [k for k in node if k not in names and k not in BUILD_KEYS]
        if bad:
            raise ConfigOverrideError(
                f'{section} in {source}: {builder} takes no argument(s) {bad}' + _did_you_mean(bad[0], names)
            )


def check_trains_something(cfg: Any, source: str = 'the config') -> None:
    """Refuses ``train_cfg.max_epochs`` / ``max_iters`` below 1 (the run would write nothing)."""
    train = cfg.get('train_cfg') or {}
    for key in ('max_epochs', 'max_iters'):
        value = train.get(key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
            raise ConfigOverrideError(
                f'train_cfg.{key}={value!r} in {source}: training would run no {key[4:-1]} and write no '
                'checkpoint; set it to a positive integer'
            )
