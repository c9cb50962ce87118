"""LaGS: Latent Gaussian Splatting for 4D Panoptic Occupancy Tracking, an MMDetection3D plugin.

Importing ``lags`` registers every component into mmdet3d's registries (configs do it with
``custom_imports=dict(imports=['lags'], allow_failed_imports=False)``).
"""

from . import apis, datasets, engine, evaluation, models, ops, structures  # noqa: F401  (registration)
from .version import __version__

__all__ = ['__version__']
