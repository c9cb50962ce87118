# The Per-Frame baseline on the stage-2 weights (the association lower bound of Table I): every frame
# is decoded by the stage-2 model without track queries and merged as a single frame, each instance
# with a fresh id (LaGSPerFrameAssociator). Test it with the stage-2 checkpoint: its refiner is not
# used. The model is the stage-2 model without its tracking parts (tests/engine/test_configs.py).
_base_ = [
    './lags-2s_v99_8xb1-12e_occ3d-nus-panoptic-stage1.py',
    '../_base_/models/lags_tracking.py',
]

load_from = 'work_dirs/lags-2s_v99_8xb1-12e_occ3d-nus-panoptic-stage1/epoch_12.pth'
load_from_partial = dict(allow_missing={{_base_.lags_stage2_new_modules}}, allow_unexpected=('refiner.',))
model = dict(
    type='LaGSAssociationTracker',
    decoder={{_base_.lags_stage2_model.decoder}},
    tracker=dict(type='LaGSPerFrameAssociator'),
    # An instance is kept where its score passes the tracker's birth threshold, the score a LaGS
    # track must pass to be born: the two then differ only in the association.
    panoptic_fusion_head=dict(score_thr={{_base_.lags_tracker.birth_score_thr}}),
)
