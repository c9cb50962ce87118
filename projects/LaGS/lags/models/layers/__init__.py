from .cotr_voxel_layer import LaGSCOTRVoxelLayer
from .hierarchical_gaussian_layer import FINE_ONLY_OPS, LAYER_OPS, LaGSHierarchicalGaussianLayer
from .hierarchical_gaussian_transformer import LaGSHierarchicalGaussianTransformer
from .multi_stream_serialized_attention import SMSALayer
from .multiview_deformable_cross_attention import (
    LaGSMultiViewDeformableCrossAttention,
    project_keypoints,
    project_points,
)
from .positional_encodings import (
    CameraRayEncoding,
    LaGSFourierPositionalEncoding,
    LaGSKeypointSineEncoding,
    LaGSMultiViewSineEmbedding,
    LaGSMultiViewSineEncoding,
    LaGSPerspectiveRayEncoding,
    LaGSPETRPositionEmbedding3D,
    fourier_features,
    image_padding_mask,
    multiview_sine_features,
    ray_depths,
    ray_points,
    sine_encoding,
    sine_waves,
)
from .post_norm_attention import LaGSPostNormAttention
from .post_norm_ffn import LaGSPostNormFFN
from .query_mlp import LaGSQueryMLP
from .sliding_window_self_attention import LaGSSlidingWindowSelfAttention

__all__ = [
    'LaGSCOTRVoxelLayer',
    'LaGSFourierPositionalEncoding',
    'SMSALayer',
    'fourier_features',
    'FINE_ONLY_OPS',
    'LAYER_OPS',
    'LaGSHierarchicalGaussianLayer',
    'LaGSHierarchicalGaussianTransformer',
    'LaGSKeypointSineEncoding',
    'LaGSMultiViewDeformableCrossAttention',
    'project_keypoints',
    'project_points',
    'LaGSMultiViewSineEncoding',
    'image_padding_mask',
    'LaGSPerspectiveRayEncoding',
    'CameraRayEncoding',
    'LaGSMultiViewSineEmbedding',
    'LaGSPETRPositionEmbedding3D',
    'multiview_sine_features',
    'ray_depths',
    'ray_points',
    'sine_encoding',
    'sine_waves',
    'LaGSPostNormAttention',
    'LaGSPostNormFFN',
    'LaGSQueryMLP',
    'LaGSSlidingWindowSelfAttention',
]
