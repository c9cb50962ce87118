"""The non-finite training guard: unit tests of its parts, then whole runs of tools/train.py.

Whole runs use the toy model of ``toy_components.py``, whose ``nan_iters`` makes ``loss_mse``
NaN at chosen iterations (16 samples / batch 2: 8 iterations per epoch, 1-based in messages).
"""

from __future__ import annotations

import glob
import math
import os.path as osp
import re
import time

import pytest
import torch
from mmengine.optim import OptimWrapper

from tests.conftest import PYTHON, REPO_ROOT
from tests.engine._runs import (
    HERE,
    RUN_TIMEOUT_S,
    TOY_CONFIG,
    finite_checkpoints,
    run_log,
    run_subprocess,
    run_tool,
)

TRAIN = osp.join(REPO_ROOT, 'tools', 'train.py')


# --- parts ---------------------------------------------------------------------------------------


def _guarded(model: torch.nn.Module, lr: float = 0.1, wrapper_cls=OptimWrapper, **guard):
    from lags.engine import guard_optim_wrapper

    wrapper = wrapper_cls(optimizer=torch.optim.SGD(model.parameters(), lr=lr))
    return guard_optim_wrapper(wrapper, **guard)


def test_nan_loss_step_is_refused_and_leaves_the_weights_unchanged():
    model = torch.nn.Linear(3, 1)
    wrapper = _guarded(model)
    assert type(wrapper).__name__ == 'LaGSGuardedOptimWrapper'
    before = [p.detach().clone() for p in model.parameters()]
    wrapper.update_params(model(torch.randn(4, 3)).sum() * math.nan)
    for p, b in zip(model.parameters(), before):
        assert torch.equal(p, b)
        assert p.grad is None or not p.grad.any()  # the NaN gradients were dropped
    (step,) = wrapper.pop_nonfinite_steps()
    assert step.loss_nonfinite and math.isnan(step.grad_norm) and not step.params_nonfinite
    assert wrapper.applied_steps == 0 and wrapper.pop_nonfinite_steps() == []
    wrapper.update_params(model(torch.randn(4, 3)).sum())  # a finite step goes through
    assert wrapper.applied_steps == 1 and wrapper.pop_nonfinite_steps() == []
    assert not torch.equal(model.weight, before[0])


def test_finite_loss_with_infinite_gradient_is_refused():
    model = torch.nn.Linear(2, 1)
    wrapper = _guarded(model)
    weight = model.weight.detach().clone()
    # sqrt(w - w) is 0 in the forward pass but has an infinite derivative.
    loss = torch.sqrt(model.weight - model.weight.detach()).sum()
    assert torch.isfinite(loss)
    wrapper.update_params(loss)
    (step,) = wrapper.pop_nonfinite_steps()
    assert not step.loss_nonfinite and not math.isfinite(step.grad_norm)
    assert torch.equal(model.weight, weight)


def test_step_that_overflows_the_weights_is_reported():
    model = torch.nn.Linear(2, 1)
    wrapper = _guarded(model, lr=1e38)
    wrapper.update_params(model(torch.full((1, 2), 1e3)).sum())  # finite gradients, inf weights
    (step,) = wrapper.pop_nonfinite_steps()
    assert step.params_nonfinite and not step.loss_nonfinite and math.isfinite(step.grad_norm)


def test_bf16_wrapper_is_guarded_natively_and_inactive_until_enabled():
    from lags.engine import LaGSBF16OptimWrapper, LaGSNonFiniteGuardMixin, guard_optim_wrapper

    model = torch.nn.Linear(3, 2)
    wrapper = LaGSBF16OptimWrapper(optimizer=torch.optim.SGD(model.parameters(), lr=0.1))
    assert isinstance(wrapper, LaGSNonFiniteGuardMixin) and not wrapper.nonfinite_guard_enabled
    assert guard_optim_wrapper(wrapper) is wrapper and type(wrapper) is LaGSBF16OptimWrapper
    assert wrapper.nonfinite_guard_enabled
    weight = model.weight.detach().clone()
    with wrapper.optim_context(model):
        out = model(torch.randn(4, 3))
    assert out.dtype == torch.bfloat16
    wrapper.update_params(out.float().sum() * math.inf)
    assert torch.equal(model.weight, weight)
    assert wrapper.pop_nonfinite_steps()[0].loss_nonfinite


def test_unguarded_wrapper_keeps_mmengine_behaviour():
    from lags.engine import LaGSBF16OptimWrapper

    model = torch.nn.Linear(3, 1)
    wrapper = LaGSBF16OptimWrapper(optimizer=torch.optim.SGD(model.parameters(), lr=0.1))
    wrapper.update_params(model(torch.randn(2, 3)).sum() * math.nan)
    assert torch.isnan(model.weight).all()  # what the guard prevents
    assert wrapper.pop_nonfinite_steps() == [] and wrapper.applied_steps == 0


def test_guard_optim_wrapper_rejects_other_objects_and_reuses_its_class():
    from lags.engine import guard_optim_wrapper

    with pytest.raises(TypeError, match='OptimWrapper'):
        guard_optim_wrapper(torch.optim.SGD(torch.nn.Linear(1, 1).parameters(), lr=0.1))
    a, b = _guarded(torch.nn.Linear(1, 1)), _guarded(torch.nn.Linear(1, 1))
    assert type(a) is type(b)


def test_guard_still_applies_after_mmengine_schedulers_wrapped_step():
    """mmengine's schedulers, built before any hook, replace ``step`` by a counting wrapper."""
    from mmengine.optim import MultiStepLR

    from lags.engine import guard_optim_wrapper

    model = torch.nn.Linear(2, 1)
    wrapper = OptimWrapper(optimizer=torch.optim.SGD(model.parameters(), lr=0.1))
    MultiStepLR(wrapper, milestones=[5])
    assert 'step' in vars(wrapper)
    guard_optim_wrapper(wrapper)
    weight = model.weight.detach().clone()
    wrapper.update_params(model(torch.ones(1, 2)).sum() * math.nan)
    assert torch.equal(model.weight, weight) and wrapper.pop_nonfinite_steps()
    before = wrapper._global_step
    wrapper.update_params(model(torch.ones(1, 2)).sum())
    assert wrapper.applied_steps == 1 and wrapper._global_step == before + 1


def test_forward_errors_name_the_iteration_and_nonfinite_ones_stop_cleanly():
    from lags.engine import LaGSNonFiniteError

    model = torch.nn.Linear(1, 1)
    wrapper = _guarded(model)
    with pytest.raises(KeyError):  # no note source set yet: untouched
        with wrapper.optim_context(model):
            raise KeyError('x')
    wrapper.set_forward_note(lambda: 'the forward pass of training iteration 7 failed')
    with pytest.raises(
        LaGSNonFiniteError, match='iteration 7 failed: ValueError: gaussian_splat: means contain NaN'
    ):
        with wrapper.optim_context(model):
            raise ValueError('gaussian_splat: means contain NaN or inf')
    with pytest.raises(IndexError) as info:
        with wrapper.optim_context(model):
            raise IndexError('index 3 is out of bounds')
    assert 'training iteration 7' in '\n'.join(getattr(info.value, '__notes__', []))


def test_all_finite_and_nonfinite_keys():
    from lags.engine.nonfinite import all_finite, list_names, nonfinite_keys

    assert bool(all_finite([torch.full((3,), 1e30), torch.zeros(2)]))  # no L2 overflow
    assert not bool(all_finite([torch.zeros(2), torch.tensor([1.0, math.nan])]))
    assert not bool(all_finite([torch.tensor([-math.inf])]))
    assert bool(all_finite([]))
    tree = {
        'a': torch.zeros(2),
        'b': {'w': torch.tensor([math.nan]), 'steps': torch.tensor([3])},
        'c': [torch.ones(1), torch.tensor([math.inf])],
    }
    assert nonfinite_keys(tree, 'ckpt') == ['ckpt.b.w', 'ckpt.c.1']
    assert list_names(['x', 'y', 'z'], limit=2) == 'x, y, ... and 1 more'


def test_last_good_checkpoint(tmp_path):
    from lags.engine.nonfinite import last_good_checkpoint

    assert last_good_checkpoint(str(tmp_path)) == 'none yet'
    assert last_good_checkpoint(None) == 'none yet'
    ckpt = tmp_path / 'epoch_1.pth'
    (tmp_path / 'last_checkpoint').write_text(str(ckpt))
    assert 'the file is gone' in last_good_checkpoint(str(tmp_path))
    ckpt.write_bytes(b'')
    assert last_good_checkpoint(str(tmp_path)) == str(ckpt)


def test_nonfinite_terms_and_hook_arguments():
    from lags.engine import LaGSNonFiniteGuardHook
    from lags.engine.hooks.nonfinite_guard_hook import nonfinite_terms

    outputs = {'loss': torch.tensor(math.nan), 'loss_a': torch.tensor(1.0), 'loss_b': torch.tensor(-math.inf)}
    terms = nonfinite_terms(outputs)
    assert list(terms) == ['loss', 'loss_b'] and terms['loss_b'] == -math.inf
    assert nonfinite_terms(None) == {} and math.isnan(nonfinite_terms({'acc': math.nan})['acc'])
    assert nonfinite_terms({'count': torch.tensor(3), 'loss': 0.5}) == {}
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match='max_skipped_steps'):
            LaGSNonFiniteGuardHook(max_skipped_steps=bad)


def test_hook_is_registered_and_on_by_default():
    from mmdet3d.registry import HOOKS
    from mmengine.config import Config

    import lags

    assert HOOKS.get('LaGSNonFiniteGuardHook') is lags.engine.LaGSNonFiniteGuardHook
    runtime = Config.fromfile(osp.join(REPO_ROOT, 'configs', '_base_', 'default_runtime.py'))
    assert runtime.default_hooks.nonfinite_guard == dict(type='LaGSNonFiniteGuardHook', max_skipped_steps=0)
    # Strict loading unless a config or flag allows more.
    assert runtime.load_from_partial == dict(allow_missing=(), allow_all=False)


def test_runner_refuses_to_save_nonfinite_weights(tmp_path, monkeypatch):
    from mmengine.config import Config
    from mmengine.registry import RUNNERS

    import lags  # noqa: F401
    from lags.engine import LaGSNonFiniteError

    monkeypatch.syspath_prepend(HERE)
    cfg = Config.fromfile(TOY_CONFIG)
    cfg.work_dir = str(tmp_path)
    cfg.launcher = 'none'
    cfg.experiment_name = f'toy_save_guard_{tmp_path.name}'
    runner = RUNNERS.build(cfg)
    with torch.no_grad():
        runner.model.linear.weight[0, 1] = math.nan
    with pytest.raises(LaGSNonFiniteError, match=r'state_dict\.linear\.weight') as info:
        runner.save_checkpoint(str(tmp_path), 'epoch_1.pth')
    assert 'epoch_1.pth' in str(info.value) and 'last good checkpoint: none yet' in str(info.value)
    assert not glob.glob(str(tmp_path / '*.pth')) and not glob.glob(str(tmp_path / '.*.partial'))


# --- whole runs (tools/train.py main() in this process unless a subprocess is needed) ------------


@pytest.fixture
def toy_importable(monkeypatch):
    monkeypatch.syspath_prepend(HERE)


def _train(work_dir, *cfg_options: str, extra: tuple[str, ...] = ()) -> tuple[str | None, str]:
    """(exit message or None, log text) of tools/train.py on the toy config."""
    exit_message = run_tool('train', TOY_CONFIG, '--work-dir', str(work_dir), *extra, cfg_options=cfg_options)
    return exit_message, run_log(work_dir)


def _stop_message(exit_message: str | None) -> str:
    assert exit_message is not None and exit_message.startswith('error: LaGSNonFiniteGuardHook: stopping'), (
        exit_message
    )
    return exit_message


def test_nan_loss_stops_the_command_line_run_cleanly_at_the_first_bad_iteration(tmp_path):
    work = tmp_path / 'run'
    # runner.iter 9 = iteration 10 = the 2nd iteration of epoch 2; epoch_1.pth exists by then.
    proc = run_subprocess(
        [PYTHON, TRAIN, TOY_CONFIG, '--work-dir', str(work), '--device', 'cpu',
         '--cfg-options', 'model.nan_iters=[9]', 'model.aux_weight=0.1']
    )  # fmt: skip
    err = proc.stderr
    assert proc.returncode == 1, (proc.stdout + err)[-4000:]
    assert 'Traceback' not in err and 'error: LaGSNonFiniteGuardHook: stopping' in err, err[-4000:]
    assert 'non-finite training step at iteration 10 (epoch 2)' in err
    assert 'loss_mse=nan' in err and 'loss=nan' in err and 'loss_aux' not in err
    assert f'last good checkpoint: {work / "epoch_1.pth"}' in err
    assert 'Epoch(train) [2][1/8]' in proc.stdout and 'Epoch(train) [2][2/8]' not in proc.stdout
    assert finite_checkpoints(work) == ['epoch_1.pth']
    assert (work / 'last_checkpoint').read_text().strip() == str(work / 'epoch_1.pth')


def test_bf16_run_stops_at_iteration_one_with_no_checkpoint_yet(tmp_path, toy_importable):
    message, log = _train(tmp_path, 'model.nan_iters=[0]', extra=('--amp',))
    message = _stop_message(message)
    assert 'guarding LaGSBF16OptimWrapper' in log
    assert 'at iteration 1 (epoch 1)' in message and 'loss_mse=nan' in message
    assert 'last good checkpoint: none yet' in message and message.split('error: ', 1)[1] in log
    assert finite_checkpoints(tmp_path) == [] and not (tmp_path / 'last_checkpoint').exists()


def test_diverging_learning_rate_ends_in_the_same_clean_stop(tmp_path, toy_importable):
    message, log = _train(tmp_path, 'optim_wrapper.optimizer.type=SGD', 'optim_wrapper.optimizer.lr=1e6')
    message = _stop_message(message)
    assert re.search(
        r'at iteration \d+ \(epoch 1\): non-finite loss terms: loss=inf'
        r'|of iteration \d+ left non-finite weights',
        message,
    ), message
    finite_checkpoints(tmp_path)


def test_skip_mode_skips_the_allowed_number_of_steps_then_stops(tmp_path, toy_importable):
    message, log = _train(
        tmp_path, 'model.nan_iters=[2,3,4]', 'default_hooks.nonfinite_guard.max_skipped_steps=2'
    )
    message = _stop_message(message)
    assert 'skipped the optimizer step of iteration 3 (non-finite loss terms: loss=nan, loss_mse=nan' in log
    assert 'skipped the optimizer step of iteration 4' in log and '2 of at most 2 skipped steps' in log
    assert 'at iteration 5 (epoch 1)' in message and 'skipped iterations 3, 4' in message
    finite_checkpoints(tmp_path)


def test_skip_mode_recovers_from_isolated_bad_steps(tmp_path, toy_importable):
    message, log = _train(
        tmp_path,
        'model.nan_iters=[2]',
        'default_hooks.nonfinite_guard.max_skipped_steps=1',
        'train_cfg.max_epochs=1',
    )
    assert message is None
    assert 'skipped the optimizer step of iteration 3' in log and '1 of at most 1 skipped steps' in log
    assert finite_checkpoints(tmp_path) == ['epoch_1.pth']


def test_gradient_accumulation_reports_the_bad_micro_step_at_the_update(tmp_path, toy_importable):
    # Updates every 2 iterations: the NaN of iteration 3 poisons the update of iteration 4.
    message, log = _train(tmp_path, 'model.nan_iters=[2]', 'optim_wrapper.accumulative_counts=2')
    message = _stop_message(message)
    assert (
        'at iteration 4 (epoch 1): non-finite loss terms at iterations [3]: loss=nan, loss_mse=nan' in message
    )
    finite_checkpoints(tmp_path)


def test_two_process_gloo_run_stops_every_rank_together(tmp_path):
    from tests.engine.test_training_plumbing import _free_port

    start = time.monotonic()
    proc = run_subprocess(
        [
            PYTHON,
            '-m',
            'torch.distributed.run',
            '--nproc_per_node',
            '2',
            '--master_port',
            str(_free_port()),
            TRAIN,
            TOY_CONFIG,
            '--launcher',
            'pytorch',
            '--work-dir',
            str(tmp_path),
            '--cfg-options',
            'model.nan_iters=[1]',
            'model.nan_ranks=[1]',  # only rank 1 sees the NaN
        ]
    )
    assert proc.returncode != 0, (proc.stdout + proc.stderr)[-4000:]
    stops = re.findall(
        r'error: LaGSNonFiniteGuardHook: stopping: non-finite training step at iteration 2 ', proc.stderr
    )
    assert len(stops) == 2, proc.stderr[-4000:]  # both ranks, at the same iteration
    assert 'loss_mse=nan (rank 1)' in proc.stderr
    assert time.monotonic() - start < RUN_TIMEOUT_S
    assert finite_checkpoints(tmp_path) == []
