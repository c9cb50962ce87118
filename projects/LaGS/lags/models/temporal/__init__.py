"""SGE's temporal Gaussian memory modules: ego-motion compensation, FoV test, confidence, pruning."""

from .confidence import NUSCENES_MOVABLE_CLASSES, WAYMO_MOVABLE_CLASSES, LaGSOpacityConfidence
from .ego_motion import LaGSFeatureAwareEMC, LaGSGeometricEMC, LaGSIdentityEMC
from .pruning import LaGSGaussianPruning, num_fresh
from .visibility import LaGSCameraFoV, in_camera_fov

__all__ = [
    'NUSCENES_MOVABLE_CLASSES',
    'WAYMO_MOVABLE_CLASSES',
    'LaGSCameraFoV',
    'LaGSFeatureAwareEMC',
    'LaGSGaussianPruning',
    'LaGSGeometricEMC',
    'LaGSIdentityEMC',
    'LaGSOpacityConfidence',
    'in_camera_fov',
    'num_fresh',
]
