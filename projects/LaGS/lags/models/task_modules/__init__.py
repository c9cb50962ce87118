from .bbox3d_l1_cost import LaGSBBox3DL1Cost
from .box_coder_3d import BOX_CODE_SIZE, decode_boxes_3d, encode_boxes_3d
from .lags_hungarian_assigner_3d import LaGSHungarianAssigner3D
from .released_box_coder import (
    RELEASED_CENTRE_DIMS,
    RELEASED_CODE_SIZE,
    RELEASED_TO_BOX_CODE,
    ReleasedBoxCoder,
    boxes_to_released_code,
    released_code_to_box_code,
    released_code_to_boxes,
)

__all__ = [
    'BOX_CODE_SIZE',
    'RELEASED_CENTRE_DIMS',
    'RELEASED_CODE_SIZE',
    'RELEASED_TO_BOX_CODE',
    'LaGSBBox3DL1Cost',
    'LaGSHungarianAssigner3D',
    'ReleasedBoxCoder',
    'boxes_to_released_code',
    'decode_boxes_3d',
    'encode_boxes_3d',
    'released_code_to_box_code',
    'released_code_to_boxes',
]
