"""``LaGSBF16OptimWrapper`` (bf16 mixed precision on any device) and the non-finite step guard.

The guard lives in the optimiser wrapper because mmengine runs the optimiser step inside
``model.train_step``, before any ``after_train_iter`` hook sees the loss: a hook alone would
only learn of a NaN loss once the weights are already NaN. ``LaGSNonFiniteGuardHook`` switches
the guard on for whatever wrapper the config builds (see :func:`guard_optim_wrapper`).
"""

from __future__ import annotations

import contextlib
import functools
import re
import weakref
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import torch
from mmdet3d.registry import OPTIM_WRAPPERS
from mmengine.dist import all_reduce
from mmengine.optim import AmpOptimWrapper, OptimWrapper
from torch import nn

from .nonfinite import LaGSNonFiniteError, all_finite

#: Words by which an error raised in the forward pass says it met NaN / inf values (the input
#: checks of the ops and losses say "NaN or inf", "non-finite", "infinite").
_NONFINITE_WORDS = re.compile(r'\b(nan|inf|infinite|non-?finite)\b', re.IGNORECASE)


@dataclass
class NonFiniteStep:
    """One optimiser step the guard refused, or (``params_nonfinite``) one it could not undo.

    Attributes:
        loss_nonfinite: the loss back-propagated since the last step was NaN / inf on some rank.
        grad_norm: L2 norm of all gradients of this rank (``None`` where it was not checked).
        params_nonfinite: the step was applied with finite gradients but left NaN / inf weights.
    """

    loss_nonfinite: bool
    grad_norm: float | None
    params_nonfinite: bool = False


@dataclass
class _GuardState:
    check_grad_norm: bool
    check_params: bool
    loss_bad: torch.Tensor | None = None  # 0-d bool, OR of the losses since the last step
    refused: list[NonFiniteStep] = field(default_factory=list)
    applied_steps: int = 0
    forward_note: Callable[[], str] | None = None


class LaGSNonFiniteGuardMixin:
    """Optimiser-wrapper mixin: a step whose loss or gradient norm is NaN / inf is never applied.

    Inactive (plain mmengine behaviour) until :meth:`enable_nonfinite_guard`. Once enabled:

    - ``backward`` notes whether the loss is finite (no host synchronisation);
    - ``step`` computes the gradients' L2 norm before clipping, all-reduces "loss or gradients
      non-finite" over the ranks (max), and on any rank's bad value skips ``optimizer.step()``
      on every rank together; ``update_params`` then zeroes the gradients as usual, so the bad
      gradients are dropped and the weights stay what they were;
    - after an applied step it checks that the weights are still finite (an update can
      overflow); that cannot be undone and is reported as ``params_nonfinite``.

    Refused steps are collected for :class:`LaGSNonFiniteGuardHook`, which names the iteration
    and the loss terms and stops (or skips a bounded number of steps). Backward still runs on a
    bad loss, so DDP's gradient reducer and gradient accumulation stay in step on all ranks.

    With mmengine's ``AmpOptimWrapper`` (fp16 + GradScaler) only the loss is checked: inf
    gradients are the scaler's normal signal to lower the scale and skip the step itself.
    """

    _lags_guard: _GuardState | None = None

    def enable_nonfinite_guard(self, check_grad_norm: bool = True, check_params: bool = True) -> None:
        """Switches the guard on (idempotent; the options of the last call win).

        Args:
            check_grad_norm: also refuse steps whose gradient norm is NaN / inf.
            check_params: check the weights after every applied step.
        """
        self._lags_guard = _GuardState(
            check_grad_norm=check_grad_norm and not isinstance(self, AmpOptimWrapper),
            check_params=check_params,
        )

    @property
    def nonfinite_guard_enabled(self) -> bool:
        """Whether :meth:`enable_nonfinite_guard` has been called."""
        return self._lags_guard is not None

    @property
    def applied_steps(self) -> int:
        """Optimiser steps applied since the guard was enabled (refused ones not counted)."""
        return 0 if self._lags_guard is None else self._lags_guard.applied_steps

    def pop_nonfinite_steps(self) -> list[NonFiniteStep]:
        """The refused / non-finite steps since the last call (identical on every rank)."""
        if self._lags_guard is None:
            return []
        steps, self._lags_guard.refused = self._lags_guard.refused, []
        return steps

    def set_forward_note(self, note: Callable[[], str] | None) -> None:
        """A callable whose text is added to any exception raised in the training forward pass."""
        if self._lags_guard is not None:
            self._lags_guard.forward_note = note

    def backward(self, loss: torch.Tensor, **kwargs) -> None:
        guard = self._lags_guard
        if guard is not None:
            bad = ~torch.isfinite(loss.detach()).all()
            guard.loss_bad = bad if guard.loss_bad is None else guard.loss_bad | bad.to(guard.loss_bad.device)
        super().backward(loss, **kwargs)

    def step(self, **kwargs) -> None:
        guard = self._lags_guard
        if guard is None:
            super().step(**kwargs)
            return
        params = [p for group in self.optimizer.param_groups for p in group['params']]
        grads = [p.grad for p in params if p.grad is not None]
        device = grads[0].device if grads else (params[0].device if params else torch.device('cpu'))
        loss_bad = guard.loss_bad if guard.loss_bad is not None else torch.tensor(False)
        guard.loss_bad = None
        grad_norm = None
        grad_bad = torch.tensor(False)
        if guard.check_grad_norm and grads:
            grad_norm = torch.nn.utils.get_total_norm(grads, norm_type=2.0)
            grad_bad = ~torch.isfinite(grad_norm)
        flags = torch.stack([loss_bad.to(device), grad_bad.to(device)]).float()
        all_reduce(flags, op='max')  # no-op without a process group
        loss_nonfinite, grad_nonfinite = (bool(v) for v in flags.tolist())
        norm = None if grad_norm is None else float(grad_norm)
        if loss_nonfinite or grad_nonfinite:
            guard.refused.append(NonFiniteStep(loss_nonfinite=loss_nonfinite, grad_norm=norm))
            return  # update_params zeroes the gradients next: the bad step leaves no trace
        super().step(**kwargs)
        guard.applied_steps += 1
        if guard.check_params:
            bad_params = (~all_finite(params)).to(device).float().reshape(1)
            all_reduce(bad_params, op='max')
            if bool(bad_params.item()):
                guard.refused.append(
                    NonFiniteStep(loss_nonfinite=False, grad_norm=norm, params_nonfinite=True)
                )

    @contextlib.contextmanager
    def optim_context(self, model: nn.Module) -> Iterator[None]:
        """The parent's context; an error in the guarded training forward pass gets the iteration.

        An error whose message speaks of NaN / inf (e.g. a splat input check tripped by
        exploding activations) becomes :class:`LaGSNonFiniteError`, the guard's clean stop;
        any other error keeps its type and gets the iteration as a note.
        """
        with super().optim_context(model):
            try:
                yield
            except Exception as exc:
                guard = self._lags_guard
                if guard is None or guard.forward_note is None or isinstance(exc, LaGSNonFiniteError):
                    raise
                note = guard.forward_note()
                if _NONFINITE_WORDS.search(str(exc)):
                    raise LaGSNonFiniteError(
                        f'{note}: {type(exc).__name__}: {exc} (non-finite values inside the model)'
                    ) from exc
                if hasattr(exc, 'add_note'):
                    exc.add_note(note)
                raise


#: Guarded subclasses made by :func:`guard_optim_wrapper`, one per wrapper class.
_GUARDED_CLASSES: dict[type, type] = {}


def guard_optim_wrapper(
    wrapper: OptimWrapper, check_grad_norm: bool = True, check_params: bool = True
) -> LaGSNonFiniteGuardMixin:
    """Enables the non-finite guard on ``wrapper``, whatever its class.

    Configs use plain ``OptimWrapper`` as well as ``LaGSBF16OptimWrapper``. A wrapper without
    :class:`LaGSNonFiniteGuardMixin` gets its class replaced by a subclass ``LaGSGuarded<Name>``
    that adds the mixin in front (same state, same behaviour until a step is non-finite).

    Args:
        wrapper: an mmengine ``OptimWrapper`` (not an ``OptimWrapperDict``: guard its members).
        check_grad_norm / check_params: see :meth:`LaGSNonFiniteGuardMixin.enable_nonfinite_guard`.
    Returns:
        the same object, now guarded.
    """
    if not isinstance(wrapper, OptimWrapper):
        raise TypeError(f'guard_optim_wrapper needs an mmengine OptimWrapper, got {type(wrapper).__name__}')
    if not isinstance(wrapper, LaGSNonFiniteGuardMixin):
        cls = type(wrapper)
        guarded = _GUARDED_CLASSES.get(cls)
        if guarded is None:
            guarded = type(
                f'LaGSGuarded{cls.__name__}', (LaGSNonFiniteGuardMixin, cls), {'__module__': __name__}
            )
            _GUARDED_CLASSES[cls] = guarded
        wrapper.__class__ = guarded
        _recount_step(wrapper)
    wrapper.enable_nonfinite_guard(check_grad_norm=check_grad_norm, check_params=check_params)
    return wrapper


def _recount_step(wrapper: OptimWrapper) -> None:
    """Points a step counter that mmengine's parameter schedulers installed at the guarded ``step``.

    The schedulers (built before any hook runs) replace ``wrapper.step`` by an instance attribute
    that counts calls and then runs the method of the class the wrapper had *then*; left alone,
    it would bypass the guard. The counter is kept (schedulers read ``_global_step``).
    """
    counted = wrapper.__dict__.pop('step', None)
    if counted is None or not getattr(counted, '_with_counter', False):
        if counted is not None:
            wrapper.step = counted  # not mmengine's counter: leave it as it was
        return
    ref = weakref.ref(wrapper)  # no reference cycle through the instance's own attribute

    @functools.wraps(type(wrapper).step)
    def step(*args, **kwargs):
        instance = ref()
        instance._global_step += 1
        return type(instance).step(instance, *args, **kwargs)

    step._with_counter = True
    wrapper.step = step


@OPTIM_WRAPPERS.register_module()
class LaGSBF16OptimWrapper(LaGSNonFiniteGuardMixin, OptimWrapper):
    """Runs the forward pass under ``torch.autocast(dtype=bfloat16)`` on the model's device.

    Why not mmengine's ``AmpOptimWrapper``: it asserts a GPU in its constructor, so ``--amp``
    cannot run on CPU. bf16 has fp32's exponent range, so no loss scaling is needed (the paper
    trains in bf16). Geometry that must stay fp32 (projection, splatting coordinates) is guarded
    inside the modules themselves. The non-finite guard (:class:`LaGSNonFiniteGuardMixin`) is
    built in; ``LaGSNonFiniteGuardHook`` switches it on.
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)

    @contextlib.contextmanager
    def optim_context(self, model: nn.Module) -> Iterator[None]:
        device_type = 'cpu'
        for param in model.parameters():
            device_type = param.device.type
            break
        with super().optim_context(model), torch.autocast(device_type=device_type, dtype=torch.bfloat16):
            yield
