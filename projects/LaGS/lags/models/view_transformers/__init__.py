from .camera_aware_depth_net import CameraAwareDepthNet, depth_camera_params
from .depth_bins import depth_bin_centres, depth_bin_edges, depth_to_bin, lifting_depths
from .lss_geometry import image_to_frame, lss_frustum_points
from .lss_view_transformer import LSSViewTransformer, float32_grid_shape
from .lss_voxel_pool import LSS_POOL_IMPLS, LSSPoolingPlan, build_pooling_plan, lss_voxel_pool, voxel_coords

__all__ = [
    'CameraAwareDepthNet',
    'depth_camera_params',
    'LSS_POOL_IMPLS',
    'LSSPoolingPlan',
    'LSSViewTransformer',
    'build_pooling_plan',
    'depth_bin_centres',
    'depth_bin_edges',
    'depth_to_bin',
    'float32_grid_shape',
    'image_to_frame',
    'lifting_depths',
    'lss_frustum_points',
    'lss_voxel_pool',
    'voxel_coords',
]
