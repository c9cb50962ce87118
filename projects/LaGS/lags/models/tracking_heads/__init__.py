"""Neural heads of the tracking stages: the spatio-temporal refiner (stage 16) and the CTVIS
association-embedding head (their losses are in :mod:`..losses`, the stateful trackers in
:mod:`..trackers`)."""

from .ctvis_embed_head import CTVISEmbedHead
from .pf_track_refiner import PFTrackRefiner, STReasonerOutput, time_stamp_encoding

__all__ = ['CTVISEmbedHead', 'PFTrackRefiner', 'STReasonerOutput', 'time_stamp_encoding']
