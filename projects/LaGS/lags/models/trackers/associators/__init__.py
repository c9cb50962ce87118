"""Association baselines of the paper (Table I) as registered tracker modules (docs/baselines.md)."""

from .ab3dmot import ConstantVelocityKalman, LaGSAB3DMOTAssociator, box_iou_3d, fit_box
from .base import AssocFrame, LaGSAssociator, instances_from_panoptic, match, relabel
from .ctvis import LaGSCTVISAssociator
from .lca import LaGSLCAAssociator, mask_iou, warp_masks
from .minvis import LaGSMinVISAssociator, cosine_similarity
from .perframe import LaGSPerFrameAssociator

#: ``tools/track_offline.py`` METHOD -> registered type.
ASSOCIATORS = dict(
    perframe='LaGSPerFrameAssociator',
    minvis='LaGSMinVISAssociator',
    ctvis='LaGSCTVISAssociator',
    lca='LaGSLCAAssociator',
    ab3dmot='LaGSAB3DMOTAssociator',
)

__all__ = [
    'ASSOCIATORS',
    'AssocFrame',
    'ConstantVelocityKalman',
    'LaGSAB3DMOTAssociator',
    'LaGSAssociator',
    'LaGSCTVISAssociator',
    'LaGSLCAAssociator',
    'LaGSMinVISAssociator',
    'LaGSPerFrameAssociator',
    'box_iou_3d',
    'cosine_similarity',
    'fit_box',
    'instances_from_panoptic',
    'mask_iou',
    'match',
    'relabel',
    'warp_masks',
]
