from .cp_fpn import LaGSCPFPN
from .lags_fpn import LaGSFPN

__all__ = ['LaGSCPFPN', 'LaGSFPN']
