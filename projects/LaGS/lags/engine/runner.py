"""``LaGSRunner``: mmengine's Runner, made to work the same on CPU, 1 GPU and 8-GPU DDP."""

from __future__ import annotations

import os
import os.path as osp

import torch
from mmengine.dist import is_distributed, is_main_process
from mmengine.model import is_model_wrapper
from mmengine.registry import RUNNERS
from mmengine.runner import Runner
from mmengine.runner.checkpoint import _load_checkpoint, _load_checkpoint_to_model

from .checkpoint import checkpoint_fit, checkpoint_state_dict, enforce_checkpoint_fit, partial_load_policy
from .dist import init_dist_any_device
from .nonfinite import LaGSNonFiniteError, last_good_checkpoint, list_names, nonfinite_keys

#: mmengine's default ``revise_keys`` of ``Runner.load_checkpoint``: strip DDP's ``module.``.
_REVISE_KEYS = ((r'^module.', ''),)


@RUNNERS.register_module()
class LaGSRunner(Runner):
    """A :class:`mmengine.runner.Runner` that behaves the same on every device, and guards checkpoints.

    - Distributed set-up without CUDA: the process group is created with gloo (mmengine's own
      launcher code calls ``torch.cuda.set_device`` unconditionally and asks for nccl).
    - DDP wrapping without CUDA: ``device_ids=None`` (the default wrapper passes
      ``device_ids=[LOCAL_RANK]``, which DDP rejects for CPU modules).
    - Checkpoints are written atomically (a temporary file, then ``os.replace``), so a job killed
      while saving never leaves a truncated ``epoch_N.pth`` / ``iter_N.pth`` behind, and never
      with NaN / inf weights or optimiser state (:class:`LaGSNonFiniteError` names the tensors).
    - ``load_from``, ``tools/test.py`` and ``--resume`` refuse a checkpoint whose keys or shapes
      do not fit the model, listing them, unless the config's ``load_from_partial`` (or
      ``--allow-partial-load``) allows it; an allowed partial load logs which modules start fresh.

    Registered in mmengine's root ``RUNNERS`` registry because mmdet3d's ``tools/train.py`` builds
    runners from there when a config sets ``runner_type``.
    """

    def setup_env(self, env_cfg: dict) -> None:
        if self.distributed and not is_distributed():
            dist_cfg = dict(env_cfg.get('dist_cfg', {}))
            init_dist_any_device(self.launcher, **dist_cfg)
        super().setup_env(env_cfg)

    def wrap_model(self, model_wrapper_cfg, model):
        if self.distributed and model_wrapper_cfg is None and not torch.cuda.is_available():
            model_wrapper_cfg = dict(
                type='MMDistributedDataParallel',
                device_ids=None,
                broadcast_buffers=False,
                find_unused_parameters=self.cfg.get('find_unused_parameters', False),
            )
        return super().wrap_model(model_wrapper_cfg, model)

    _lags_resuming = False

    def resume(self, filename: str, *args, **kwargs) -> None:
        """mmengine's resume; the checkpoint must fit exactly (``load_from_partial`` is for ``load_from``)."""
        self._lags_resuming = True
        try:
            super().resume(filename, *args, **kwargs)
        finally:
            self._lags_resuming = False

    def load_checkpoint(
        self, filename: str, map_location='cpu', strict: bool = False, revise_keys=_REVISE_KEYS
    ) -> dict:
        """mmengine's ``Runner.load_checkpoint`` with a fit check before anything is loaded.

        Args:
            filename: the checkpoint (local path or any mmengine scheme).
            map_location / revise_keys: as in mmengine.
            strict: ``True`` ignores ``load_from_partial``: every key and shape must match
                (always so while resuming).
        Returns:
            the loaded checkpoint dict (mmengine's ``resume`` reads the optimiser state from it).
        Raises:
            CheckpointMismatchError: keys / shapes differ beyond what ``load_from_partial`` allows.
            CheckpointReadError, FileNotFoundError: the file cannot be read (named).
        """
        checkpoint = _load_checkpoint(filename, map_location=map_location)
        self.call_hook('after_load_checkpoint', checkpoint=checkpoint)
        model = self.model.module if is_model_wrapper(self.model) else self.model
        state_dict = checkpoint_state_dict(checkpoint, filename, revise_keys)
        strict = strict or self._lags_resuming
        policy = partial_load_policy(None if strict else self.cfg.get('load_from_partial', None))
        fit = checkpoint_fit(model.state_dict(), state_dict)
        message = enforce_checkpoint_fit(fit, policy, filename)
        if message is not None:
            self.logger.warning(message)
            mismatched = {key for key, _, _ in fit.shape_mismatches}
            kept = type(state_dict)((k, v) for k, v in state_dict.items() if k not in mismatched)
            kept._metadata = state_dict._metadata
            state_dict = kept
        _load_checkpoint_to_model(model, {'state_dict': state_dict}, strict=False, revise_keys=[])
        self._has_loaded = True
        self.logger.info(f'Load checkpoint from {filename}')
        return checkpoint

    def save_checkpoint(self, out_dir: str, filename: str, *args, **kwargs) -> None:
        self._refuse_nonfinite_state(osp.join(out_dir, filename))
        local = osp.isdir(out_dir)
        if not local:
            super().save_checkpoint(out_dir, filename, *args, **kwargs)
            return
        partial = f'.{filename}.partial'
        super().save_checkpoint(out_dir, partial, *args, **kwargs)
        if is_main_process():
            os.replace(osp.join(out_dir, partial), osp.join(out_dir, filename))

    def _refuse_nonfinite_state(self, path: str) -> None:
        """Raises before anything is written when the weights or optimiser state hold NaN / inf.

        Runs on every rank (mmengine's saving is main-process only): under DDP the state is the
        same everywhere, so all ranks stop together instead of the others waiting in a collective.
        """
        model = self.model.module if is_model_wrapper(self.model) else self.model
        bad = nonfinite_keys(model.state_dict(), 'state_dict')
        optim_wrapper = getattr(self, 'optim_wrapper', None)
        if hasattr(optim_wrapper, 'state_dict'):
            bad += nonfinite_keys(optim_wrapper.state_dict(), 'optimizer')
        if bad:
            raise LaGSNonFiniteError(
                f'refusing to write checkpoint {path!r}: {len(bad)} tensors hold NaN / inf '
                f'({list_names(bad)}); last good checkpoint: {last_good_checkpoint(self.work_dir)}'
            )
