from .deformable_attention_3d import LaGSDeformableAttention3D
from .dual_stream_tracking_head import LaGSDualStreamTrackingHead
from .panoptic_fusion_head import LaGSPanopticFusionHead
from .panoptic_merge import MERGE_MODES, merge_panoptic
from .track_occ_decoder import TrackOccDecoder
from .track_occ_decoder_layer import TrackOccDecoderLayer

__all__ = [
    'MERGE_MODES',
    'LaGSDeformableAttention3D',
    'LaGSDualStreamTrackingHead',
    'LaGSPanopticFusionHead',
    'TrackOccDecoder',
    'TrackOccDecoderLayer',
    'merge_panoptic',
]
