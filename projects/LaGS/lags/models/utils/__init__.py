"""Helpers the models use to build their sub-modules from config dicts."""

from .shared_config import inject_shared

__all__ = ['inject_shared']
