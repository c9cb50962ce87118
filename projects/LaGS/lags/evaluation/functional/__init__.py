"""Framework-free metric code: the streaming 4D-POT accumulator and its helpers."""

from .prediction_io import (
    LAYOUTS,
    PredictionFileError,
    load_prediction,
    prediction_path,
    save_prediction,
    stored_shape,
)
from .report import REGION_SUFFIX, format_iou_table, to_percent
from .stq import REGIONS, SCALAR_KEYS, STQAccumulator

__all__ = [
    'LAYOUTS',
    'REGIONS',
    'REGION_SUFFIX',
    'SCALAR_KEYS',
    'PredictionFileError',
    'STQAccumulator',
    'format_iou_table',
    'load_prediction',
    'prediction_path',
    'save_prediction',
    'stored_shape',
    'to_percent',
]
