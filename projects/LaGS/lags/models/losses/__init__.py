from .ctvis_contrastive_loss import CTVISContrastiveLoss  # noqa: F401
from .depth_loss import LaGSDepthLoss  # noqa: F401
from .gaussian_depth_loss import LaGSGaussianDepthLoss  # noqa: F401
from .gaussian_fov_loss import LaGSGaussianFoVLoss  # noqa: F401
from .gaussian_semantic_loss import GaussianSemanticLoss  # noqa: F401
from .panoptic_criterion import LaGSPanopticCriterion  # noqa: F401
from .pf_track_refiner_loss import PFTrackRefinerLoss  # noqa: F401
from .voxel_ce_loss import LaGSVoxelCELoss  # noqa: F401
