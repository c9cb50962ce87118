from .cotr_encoder import COTREncoder
from .encoder_output import EncoderOutput, Gaussians
from .gaussian_decoding_head import GaussianDecodingHead
from .gaussian_query_projection import GaussianQueryProjection
from .gaussian_splatter import GaussianSplatter
from .latent_gaussian_encoder import GaussianEncoder, LatentGaussianEncoder
from .sge_encoder import SGEEncoder, SGEEncoderOutput
from .voxel_aggregate_fuse import LaGSVoxelAggregateFuse
from .voxel_to_gaussian_sampler import VoxelToGaussianSampler, voxel_centres
from .voxel_unet_merge import VoxelUNetMerge

__all__ = [
    'COTREncoder',
    'EncoderOutput',
    'GaussianDecodingHead',
    'GaussianEncoder',
    'GaussianQueryProjection',
    'GaussianSplatter',
    'Gaussians',
    'LaGSVoxelAggregateFuse',
    'LatentGaussianEncoder',
    'SGEEncoder',
    'SGEEncoderOutput',
    'VoxelToGaussianSampler',
    'VoxelUNetMerge',
    'voxel_centres',
]
