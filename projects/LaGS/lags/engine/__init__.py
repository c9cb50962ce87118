"""Engine glue: runner, checkpoint loading, bf16 optimiser wrapper, val / test loops with the release's
precision, non-finite guard, gloo exit."""

from .checkpoint import (
    CheckpointMismatchError,
    CheckpointReadError,
    load_local_checkpoint,
    register_checkpoint_loader,
)
from .dist import init_dist_any_device, register_exit_grace
from .hooks import LaGSNonFiniteGuardHook
from .loops import LaGSTestLoop, LaGSValLoop
from .nonfinite import LaGSNonFiniteError
from .optim_wrapper import LaGSBF16OptimWrapper, LaGSNonFiniteGuardMixin, guard_optim_wrapper
from .param_scheduler import LaGSOneCycleLR
from .runner import LaGSRunner

register_checkpoint_loader()
register_exit_grace()

__all__ = [
    'CheckpointMismatchError',
    'CheckpointReadError',
    'LaGSBF16OptimWrapper',
    'LaGSNonFiniteError',
    'LaGSNonFiniteGuardHook',
    'LaGSNonFiniteGuardMixin',
    'LaGSOneCycleLR',
    'LaGSRunner',
    'LaGSTestLoop',
    'LaGSValLoop',
    'guard_optim_wrapper',
    'init_dist_any_device',
    'load_local_checkpoint',
    'register_checkpoint_loader',
    'register_exit_grace',
]
