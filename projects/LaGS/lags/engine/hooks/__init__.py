"""Training hooks of LaGS (registered in mmdet3d's ``HOOKS``)."""

from .nonfinite_guard_hook import LaGSNonFiniteGuardHook

__all__ = ['LaGSNonFiniteGuardHook']
