from .deformable_attention_3d import LaGSDeformableAttention3D
from .dual_stream_tracking_head import LaGSDualStreamTrackingHead
from .multiview_sine_embedding import LaGSMultiViewSineEmbedding
from .panoptic_fusion_head import LaGSPanopticFusionHead
from .panoptic_merge import MERGE_MODES, merge_panoptic
from .petr_position_embedding import LaGSPETRPositionEmbedding3D
from .positional_encoding import sine_encoding
from .track_occ_decoder import TrackOccDecoder
from .track_occ_decoder_layer import TrackOccDecoderLayer

__all__ = [
    'MERGE_MODES',
    'LaGSDeformableAttention3D',
    'LaGSDualStreamTrackingHead',
    'LaGSMultiViewSineEmbedding',
    'LaGSPETRPositionEmbedding3D',
    'LaGSPanopticFusionHead',
    'TrackOccDecoder',
    'TrackOccDecoderLayer',
    'merge_panoptic',
    'sine_encoding',
]
