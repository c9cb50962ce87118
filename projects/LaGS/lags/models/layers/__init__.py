from .coarse_stream_layer import LaGSCoarseStreamLayer
from .cotr_voxel_layer import LaGSCOTRVoxelLayer
from .fine_stream_layer import LaGSFineStreamLayer
from .fourier_positional_encoding import LaGSFourierPositionalEncoding, fourier_features
from .hierarchical_gaussian_layer import LAYER_OPS, LaGSHierarchicalGaussianLayer
from .hierarchical_gaussian_transformer import LaGSHierarchicalGaussianTransformer
from .keypoint_sine_encoding import LaGSKeypointSineEncoding, interleaved_sine_3d
from .multi_stream_serialized_attention import LaGSMultiStreamSMSA
from .multiview_deformable_cross_attention import LaGSMultiViewDeformableCrossAttention, project_keypoints
from .multiview_image_sine_encoding import LaGSMultiViewSineEncoding, image_padding_mask
from .perspective_ray_encoding import LaGSPerspectiveRayEncoding
from .post_norm_attention import LaGSPostNormAttention
from .post_norm_ffn import LaGSPostNormFFN
from .query_mlp import LaGSQueryMLP
from .serialization_order import serialization_order
from .serialized_window_attention import LaGSSerializedWindowAttention
from .sliding_window_self_attention import LaGSSlidingWindowSelfAttention
from .smsa_layer import SMSALayer
from .spatial_cross_attention import LaGSSpatialCrossAttention, flatten_levels, project_to_cameras

__all__ = [
    'LaGSCOTRVoxelLayer',
    'LaGSCoarseStreamLayer',
    'LaGSFineStreamLayer',
    'LaGSFourierPositionalEncoding',
    'LaGSSerializedWindowAttention',
    'LaGSSpatialCrossAttention',
    'SMSALayer',
    'flatten_levels',
    'fourier_features',
    'project_to_cameras',
    'serialization_order',
    'LAYER_OPS',
    'LaGSHierarchicalGaussianLayer',
    'LaGSHierarchicalGaussianTransformer',
    'LaGSKeypointSineEncoding',
    'interleaved_sine_3d',
    'LaGSMultiStreamSMSA',
    'LaGSMultiViewDeformableCrossAttention',
    'project_keypoints',
    'LaGSMultiViewSineEncoding',
    'image_padding_mask',
    'LaGSPerspectiveRayEncoding',
    'LaGSPostNormAttention',
    'LaGSPostNormFFN',
    'LaGSQueryMLP',
    'LaGSSlidingWindowSelfAttention',
]
