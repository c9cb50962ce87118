"""Checkpoints that do not fit the model are refused (load_from, tools/test.py), listing why.

The toy model (``toy_components.py``) has ``linear.weight`` (1, 4) and ``linear.bias`` (1,);
with ``with_refiner=True`` also ``refiner.weight`` / ``refiner.bias``, as LaGS stage 2 has a
``refiner`` that stage-1 checkpoints lack.
"""

from __future__ import annotations

import os.path as osp

import pytest
import torch

from tests.conftest import PYTHON, REPO_ROOT
from tests.engine._runs import HERE, TOY_CONFIG, TOY_STAGE2_CONFIG, run_log, run_subprocess, run_tool

TEST = osp.join(REPO_ROOT, 'tools', 'test.py')


# --- parts ---------------------------------------------------------------------------------------


def _state(**shapes) -> dict:
    return {key.replace('__', '.'): torch.zeros(shape) for key, shape in shapes.items()}


def test_checkpoint_fit_lists_every_difference():
    from lags.engine.checkpoint import checkpoint_fit

    model = _state(linear__weight=(1, 4), linear__bias=(1,), refiner__weight=(1, 1))
    ckpt = _state(linear__weight=(1, 3), linear__bias=(1,), old__weight=(2,))
    fit = checkpoint_fit(model, ckpt)
    assert fit.missing == ['refiner.weight'] and fit.unexpected == ['old.weight']
    assert fit.shape_mismatches == [('linear.weight', (1, 3), (1, 4))] and not fit.exact
    assert checkpoint_fit(model, model).exact


def test_strict_policy_refuses_and_names_keys_and_both_shapes():
    from lags.engine import CheckpointMismatchError
    from lags.engine.checkpoint import PartialLoadPolicy, checkpoint_fit, enforce_checkpoint_fit

    fit = checkpoint_fit(
        _state(linear__weight=(1, 4), refiner__weight=(1, 1)), _state(linear__weight=(1, 3), old__bias=(2,))
    )
    with pytest.raises(CheckpointMismatchError) as info:
        enforce_checkpoint_fit(fit, PartialLoadPolicy(), 'stage1.pth')
    text = str(info.value)
    assert "'stage1.pth'" in text and 'missing keys' in text and 'refiner.weight' in text
    assert 'unexpected keys' in text and 'old.bias' in text
    assert 'linear.weight: checkpoint (1, 3) vs model (1, 4)' in text and '--allow-partial-load' in text
    assert (
        enforce_checkpoint_fit(checkpoint_fit(_state(a=(1,)), _state(a=(1,))), PartialLoadPolicy(), 'x')
        is None
    )


def test_allow_missing_prefixes_admit_only_those_modules():
    from lags.engine import CheckpointMismatchError
    from lags.engine.checkpoint import PartialLoadPolicy, checkpoint_fit, enforce_checkpoint_fit

    model = _state(linear__weight=(1, 4), refiner__weight=(1, 1), refiner__bias=(1,))
    policy = PartialLoadPolicy(allow_missing=('refiner.',))
    message = enforce_checkpoint_fit(checkpoint_fit(model, _state(linear__weight=(1, 4))), policy, 's1.pth')
    assert 'modules that start fresh (missing from the checkpoint): refiner (2 tensors)' in message
    with pytest.raises(CheckpointMismatchError, match=r"allowed missing prefixes: \['refiner.'\]"):
        enforce_checkpoint_fit(checkpoint_fit(model, _state(refiner__weight=(1, 1))), policy, 's1.pth')


def test_allow_unexpected_prefixes_ignore_only_those_checkpoint_modules():
    from lags.engine import CheckpointMismatchError
    from lags.engine.checkpoint import PartialLoadPolicy, checkpoint_fit, enforce_checkpoint_fit

    ckpt = _state(linear__weight=(1, 4), refiner__weight=(1, 1), refiner__bias=(1,))
    policy = PartialLoadPolicy(allow_unexpected=('refiner.',))
    message = enforce_checkpoint_fit(checkpoint_fit(_state(linear__weight=(1, 4)), ckpt), policy, 's2.pth')
    assert 'the model does not use (ignored): refiner (2 tensors)' in message
    with pytest.raises(CheckpointMismatchError, match='unexpected keys'):
        enforce_checkpoint_fit(
            checkpoint_fit(_state(refiner__weight=(1, 1)), _state(head__w=(1,))), policy, 'x'
        )


def test_allow_all_logs_what_did_not_fit():
    from lags.engine.checkpoint import PartialLoadPolicy, checkpoint_fit, enforce_checkpoint_fit

    fit = checkpoint_fit(_state(linear__weight=(1, 4), head__bias=(1,)), _state(linear__weight=(1, 3)))
    message = enforce_checkpoint_fit(fit, PartialLoadPolicy(allow_all=True), 'x.pth')
    assert 'head (1 tensors)' in message and 'linear.weight: checkpoint (1, 3) vs model (1, 4)' in message


def test_partial_load_policy_parses_and_validates_the_config_key():
    from lags.engine.checkpoint import PartialLoadPolicy, partial_load_policy

    assert partial_load_policy(None) == PartialLoadPolicy()
    assert partial_load_policy(dict(allow_missing=('refiner.',))).allow_missing == ('refiner.',)
    assert partial_load_policy(dict(allow_missing='refiner.')).allow_missing == ('refiner.',)
    assert partial_load_policy(dict(allow_all=True)).allow_all
    assert partial_load_policy(dict(allow_unexpected='refiner.')).allow_unexpected == ('refiner.',)
    for bad, match in (
        (dict(allow_mising=('x',)), 'unknown key'),
        (dict(allow_missing=[1]), 'allow_missing'),
        (dict(allow_missing=('',)), 'allow_missing'),
        (dict(allow_unexpected=[1]), 'allow_unexpected'),
        (dict(allow_all='yes'), 'allow_all'),
        ('refiner.', 'None or a dict'),
    ):
        with pytest.raises(ValueError, match=match):
            partial_load_policy(bad)


def test_checkpoint_state_dict_revises_keys_and_names_bad_files():
    from lags.engine import CheckpointReadError
    from lags.engine.checkpoint import checkpoint_state_dict

    state = _state(module__linear__weight=(1,))
    state = type(state)(state)
    revised = checkpoint_state_dict({'state_dict': state, 'meta': {}}, 'a.pth', [(r'^module\.', '')])
    assert list(revised) == ['linear.weight'] and hasattr(revised, '_metadata')
    assert list(checkpoint_state_dict(_state(w=(1,)), 'a.pth')) == ['w']  # a bare state dict
    with pytest.raises(CheckpointReadError, match="'b.pth' holds a Tensor"):
        checkpoint_state_dict(torch.zeros(1), 'b.pth')
    with pytest.raises(CheckpointReadError, match="'c.pth' has no state dict"):
        checkpoint_state_dict({'state_dict': {'w': 'not a tensor'}}, 'c.pth')


def test_unreadable_checkpoint_file_is_named(tmp_path):
    from lags.engine import CheckpointReadError, load_local_checkpoint

    good = tmp_path / 'good.pth'
    torch.save({'state_dict': _state(w=(2,))}, good)
    truncated = tmp_path / 'truncated.pth'
    truncated.write_bytes(good.read_bytes()[:40])
    with pytest.raises(CheckpointReadError, match='truncated.pth'):
        load_local_checkpoint(str(truncated))
    assert list(load_local_checkpoint(str(good))['state_dict']) == ['w']


# --- whole runs (the tools' main() in this process unless a subprocess is needed) ---------------


@pytest.fixture
def toy_importable(monkeypatch):
    monkeypatch.syspath_prepend(HERE)


@pytest.fixture
def stage1_checkpoint(tmp_path) -> str:
    """A checkpoint of the toy model without a refiner (as mmengine writes it, trimmed)."""
    generator = torch.Generator().manual_seed(0)
    path = tmp_path / 'stage1.pth'
    state = {'linear.weight': torch.randn(1, 4, generator=generator), 'linear.bias': torch.zeros(1)}
    torch.save({'meta': {'epoch': 1}, 'state_dict': state}, path)
    return str(path)


@pytest.fixture
def mismatched_checkpoint(tmp_path) -> str:
    path = tmp_path / 'other.pth'
    state = {'linear.weight': torch.zeros(1, 3), 'linear.bias': torch.zeros(1), 'x.w': torch.zeros(2)}
    torch.save({'state_dict': state}, path)
    return str(path)


def test_test_py_command_refuses_a_mismatched_checkpoint_listing_it(tmp_path, mismatched_checkpoint):
    proc = run_subprocess(
        [PYTHON, TEST, TOY_CONFIG, mismatched_checkpoint, '--work-dir', str(tmp_path), '--device', 'cpu']
    )
    assert proc.returncode == 1 and 'Traceback' not in proc.stderr, proc.stderr[-4000:]
    assert f"error: checkpoint '{mismatched_checkpoint}' does not fit the model" in proc.stderr
    assert 'linear.weight: checkpoint (1, 3) vs model (1, 4)' in proc.stderr
    assert 'unexpected keys' in proc.stderr and 'x.w' in proc.stderr and 'num_samples' not in proc.stdout


def test_test_py_allow_partial_load_scores_it_and_logs_the_differences(
    tmp_path, mismatched_checkpoint, toy_importable
):
    assert (
        run_tool(
            'test', TOY_CONFIG, mismatched_checkpoint, '--work-dir', str(tmp_path), '--allow-partial-load'
        )
        is None
    )
    log = run_log(tmp_path)
    assert f"partial load of checkpoint '{mismatched_checkpoint}'" in log
    assert 'linear.weight: checkpoint (1, 3) vs model (1, 4)' in log and 'num_samples: 10' in log


def test_stage2_from_stage1_is_allowed_and_names_the_fresh_modules(
    tmp_path, stage1_checkpoint, toy_importable
):
    exit_message = run_tool(
        'train', TOY_STAGE2_CONFIG, '--work-dir', str(tmp_path),
        cfg_options=(f'load_from={stage1_checkpoint}', 'train_cfg.max_epochs=1'),
    )  # fmt: skip
    assert exit_message is None
    log = run_log(tmp_path)
    assert 'modules that start fresh (missing from the checkpoint): refiner (2 tensors)' in log
    assert f'Load checkpoint from {stage1_checkpoint}' in log and osp.isfile(tmp_path / 'epoch_1.pth')


def test_refiner_model_without_the_allowance_is_refused(tmp_path, stage1_checkpoint, toy_importable):
    exit_message = run_tool(
        'train', TOY_CONFIG, '--work-dir', str(tmp_path),
        cfg_options=('model.with_refiner=True', f'load_from={stage1_checkpoint}'),
    )  # fmt: skip
    assert exit_message.startswith(f"error: checkpoint '{stage1_checkpoint}' does not fit the model")
    assert (
        'missing keys (in the model, not in the checkpoint; 2): refiner.weight, refiner.bias' in exit_message
    )
    assert not osp.exists(tmp_path / 'epoch_1.pth')


def test_train_allow_partial_load_accepts_any_difference(tmp_path, mismatched_checkpoint, toy_importable):
    exit_message = run_tool(
        'train', TOY_CONFIG, '--work-dir', str(tmp_path), '--allow-partial-load',
        cfg_options=(f'load_from={mismatched_checkpoint}', 'train_cfg.max_epochs=1'),
    )  # fmt: skip
    assert exit_message is None
    assert 'linear.weight: checkpoint (1, 3) vs model (1, 4)' in run_log(tmp_path)


def test_test_py_is_strict_even_where_the_config_allows_missing_modules(
    tmp_path, stage1_checkpoint, toy_importable
):
    """Scoring stage 2 with an untrained refiner is refused; the config's allowance is for training."""
    exit_message = run_tool('test', TOY_STAGE2_CONFIG, stage1_checkpoint, '--work-dir', str(tmp_path))
    assert 'refiner.weight' in exit_message and '--allow-partial-load' in exit_message


def test_resume_is_strict_even_where_the_config_allows_missing_modules(
    tmp_path, stage1_checkpoint, toy_importable
):
    """``load_from_partial`` is for initialising a new run; resuming needs the run's own checkpoint."""
    exit_message = run_tool(
        'train', TOY_STAGE2_CONFIG, '--work-dir', str(tmp_path), '--resume', stage1_checkpoint
    )
    assert exit_message.startswith(f"error: checkpoint '{stage1_checkpoint}' does not fit the model")
    assert 'refiner.weight' in exit_message
