"""``LaGSNonFiniteGuardHook``: a NaN / inf loss or gradient norm stops training cleanly.

mmengine applies the optimiser step inside ``model.train_step``, before ``after_train_iter``
hooks run, so this hook cannot veto a step by itself. It therefore switches on the guard of the
optimiser wrapper (:class:`lags.engine.optim_wrapper.LaGSNonFiniteGuardMixin`), which refuses
the bad step on every rank before ``optimizer.step()``, and then reports the refused step here,
where the loss terms of the iteration are known: it names the iteration, the non-finite terms
and the last good checkpoint, and stops every rank at once (or skips up to
``max_skipped_steps`` steps, logging each). The checkpoint save path of ``LaGSRunner`` refuses
non-finite tensors as a second line of defence.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
from mmdet3d.registry import HOOKS
from mmengine.dist import all_gather_object, get_world_size
from mmengine.hooks import Hook
from mmengine.model import is_model_wrapper
from mmengine.optim import OptimWrapper, OptimWrapperDict

from ..nonfinite import LaGSNonFiniteError, last_good_checkpoint, list_names, nonfinite_keys
from ..optim_wrapper import LaGSNonFiniteGuardMixin, NonFiniteStep, guard_optim_wrapper

_NAME = 'LaGSNonFiniteGuardHook'


def nonfinite_terms(outputs: Mapping | None) -> dict[str, float]:
    """The entries of ``train_step``'s log variables that are NaN / inf, as ``{name: value}``.

    Args:
        outputs: ``{name: 0-d tensor or float}`` (mmengine's ``log_vars``: ``'loss'`` is the
            total, the other ``loss*`` keys its terms); ``None`` gives ``{}``.
    """
    found = {}
    for name, value in (outputs or {}).items():
        if torch.is_tensor(value):
            value = value.detach()
            if not value.is_floating_point() or value.numel() == 0 or bool(torch.isfinite(value).all()):
                continue
            found[name] = float(value.float().reshape(-1)[0]) if value.numel() == 1 else math.nan
        elif isinstance(value, float) and not math.isfinite(value):
            found[name] = value
    return found


@HOOKS.register_module()
class LaGSNonFiniteGuardHook(Hook):
    """Stops training at the first non-finite loss or gradient norm; never lets it reach the weights.

    Enabled for every LaGS config by ``configs/_base_/default_runtime.py``
    (``default_hooks.nonfinite_guard``; ``None`` there switches it off).

    Args:
        max_skipped_steps: 0 (default) stops at the first bad step. N > 0 skips up to N bad
            optimiser steps over the run (each logged with its iteration and terms) and stops at
            the (N+1)-th. A step that leaves non-finite weights always stops.
        check_grad_norm: also refuse steps whose gradient L2 norm is NaN / inf (a finite loss
            can still give non-finite gradients).
        check_params: check the weights after each applied step (an update can overflow).
    """

    # After RuntimeInfoHook (VERY_HIGH), before the logger (BELOW_NORMAL), the schedulers (LOW)
    # and the checkpoint hook (VERY_LOW), so a bad iteration is reported before anything is saved.
    priority = 'ABOVE_NORMAL'

    def __init__(
        self, max_skipped_steps: int = 0, check_grad_norm: bool = True, check_params: bool = True
    ) -> None:
        if (
            isinstance(max_skipped_steps, bool)
            or not isinstance(max_skipped_steps, int)
            or max_skipped_steps < 0
        ):
            raise ValueError(f'{_NAME}: max_skipped_steps must be an int >= 0, got {max_skipped_steps!r}')
        self.max_skipped_steps = max_skipped_steps
        self.check_grad_norm = check_grad_norm
        self.check_params = check_params
        self._wrappers: list[LaGSNonFiniteGuardMixin] = []
        self._skipped: list[int] = []
        self._applied = 0
        self._pending: list[tuple[int, dict[str, float]]] = []

    def before_train(self, runner) -> None:
        wrapper = runner.optim_wrapper
        members = (
            list(wrapper.optim_wrappers.values()) if isinstance(wrapper, OptimWrapperDict) else [wrapper]
        )
        if not all(isinstance(w, OptimWrapper) for w in members):
            raise TypeError(f'{_NAME} needs mmengine OptimWrapper(s), got {type(wrapper).__name__}')
        self._wrappers = [
            guard_optim_wrapper(w, check_grad_norm=self.check_grad_norm, check_params=self.check_params)
            for w in members
        ]
        for w in self._wrappers:
            w.set_forward_note(lambda: self._forward_note(runner))
        self._skipped, self._pending = [], []
        self._applied = sum(w.applied_steps for w in self._wrappers)
        mode = 'stop at the first' if self.max_skipped_steps == 0 else f'skip up to {self.max_skipped_steps}'
        runner.logger.info(
            f'{_NAME}: guarding {", ".join(type(w).__name__ for w in self._wrappers)}; '
            f'non-finite loss / gradient norm: {mode} bad step(s)'
        )

    def after_train_iter(self, runner, batch_idx: int, data_batch=None, outputs: dict | None = None) -> None:
        iteration = runner.iter + 1  # 1-based, as mmengine's log lines print it
        terms = nonfinite_terms(outputs)
        if terms:
            self._pending.append((iteration, terms))
        steps = [step for w in self._wrappers for step in w.pop_nonfinite_steps()]
        applied = sum(w.applied_steps for w in self._wrappers)
        if not steps:
            if applied != self._applied:
                self._pending = []  # an applied step: logged NaNs were not part of the loss
            self._applied = applied
            return
        self._applied = applied
        # Every rank refused the same step (the flag was all-reduced), so all of them gather here.
        pending = all_gather_object(self._pending)
        self._pending = []
        reason = self._describe(runner, steps, pending)
        fatal = any(step.params_nonfinite for step in steps)
        if not fatal and len(self._skipped) < self.max_skipped_steps:
            self._skipped.append(iteration)
            runner.logger.warning(
                f'{_NAME}: skipped the optimizer step of iteration {iteration} ({reason}); '
                f'{len(self._skipped)} of at most {self.max_skipped_steps} skipped steps'
            )
            return
        if fatal:
            what = f'the optimizer step of iteration {iteration} left non-finite weights ({reason})'
        else:
            what = f'non-finite training step at iteration {iteration} (epoch {runner.epoch + 1}): {reason}'
            what += '; the optimizer step was not applied, the weights are unchanged'
        if self._skipped:
            what += (
                f'; more than max_skipped_steps={self.max_skipped_steps} bad steps '
                f'(skipped iterations {", ".join(map(str, self._skipped))})'
            )
        message = (
            f'{_NAME}: stopping: {what}. No checkpoint holds non-finite values; last good checkpoint: '
            f'{last_good_checkpoint(runner.work_dir)}'
        )
        runner.logger.error(message)
        raise LaGSNonFiniteError(message)

    def after_train(self, runner) -> None:
        for w in self._wrappers:
            w.set_forward_note(None)

    def _describe(self, runner, steps: list[NonFiniteStep], pending: list) -> str:
        world_size = get_world_size()
        ranks_of: dict[str, set[int]] = {}
        value_of: dict[str, float] = {}
        iterations: set[int] = set()
        for rank, records in enumerate(pending):
            for iteration, terms in records:
                iterations.add(iteration)
                for name, value in terms.items():
                    ranks_of.setdefault(name, set()).add(rank)
                    value_of[name] = value

        def term(name: str) -> str:
            text = f'{name}={value_of[name]}'
            if world_size > 1:
                text += f' (rank {", ".join(map(str, sorted(ranks_of[name])))})'
            return text

        parts = []
        if any(step.loss_nonfinite for step in steps):
            if ranks_of:
                names = sorted(ranks_of, key=lambda n: (n != 'loss', n))
                where = '' if iterations == {runner.iter + 1} else f' at iterations {sorted(iterations)}'
                parts.append(f'non-finite loss terms{where}: {", ".join(term(n) for n in names)}')
            else:
                parts.append('non-finite loss (no logged term is NaN / inf)')
        norms = [step.grad_norm for step in steps if step.grad_norm is not None]
        if norms:
            parts.append(f'gradient norm: {norms[-1]}')
        if any(step.params_nonfinite for step in steps):
            model = runner.model.module if is_model_wrapper(runner.model) else runner.model
            bad = nonfinite_keys({name: p for name, p in model.named_parameters()})
            parts.append(f'non-finite weights: {list_names(bad)}')
        return '; '.join(parts) if parts else 'non-finite step'

    @staticmethod
    def _forward_note(runner) -> str:
        return (
            f'{_NAME}: stopping: the forward pass of training iteration {runner.iter + 1} '
            f'(epoch {runner.epoch + 1}) failed; every applied optimizer step had a finite loss and '
            f'gradient norm; last good checkpoint: {last_good_checkpoint(runner.work_dir)}'
        )
