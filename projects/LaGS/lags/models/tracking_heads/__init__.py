"""Neural heads of the tracking stages: the spatio-temporal refiners (stage 16) and the CTVIS
association-embedding head (their losses are in :mod:`..losses`, the stateful trackers in
:mod:`..trackers`)."""

from .ctvis_embed_head import CTVISEmbedHead
from .pf_track_refiner import PFTrackRefiner
from .pf_track_st_reasoner import PFTrackSTReasoner, STReasonerOutput, time_stamp_encoding

__all__ = ['CTVISEmbedHead', 'PFTrackRefiner', 'PFTrackSTReasoner', 'STReasonerOutput', 'time_stamp_encoding']
