from .lags_fpn import LaGSFPN

__all__ = ['LaGSFPN']
