# The Per-Frame baseline of the smoke model on the stage-2 weights: every frame decoded without track
# queries and merged as a single frame, each instance with a fresh id (LaGSPerFrameAssociator); the
# refiner of the checkpoint is not used. The model is the smoke stage-2 model without its tracking
# parts (tests/engine/test_configs.py).
_base_ = [
    './lags-smoke_r18_1xb1-30e_synthetic-stage1.py',
    '../_base_/models/lags_tracking.py',
]

load_from = 'work_dirs/demo/stage1/epoch_30.pth'
load_from_partial = dict(allow_missing={{_base_.lags_stage2_new_modules}}, allow_unexpected=('refiner.',))
model = dict(
    type='LaGSAssociationTracker',
    decoder={{_base_.lags_stage2_model.decoder}},
    tracker=dict(type='LaGSPerFrameAssociator'),
    # An instance is kept where its score passes the tracker's birth threshold, the score a LaGS
    # track must pass to be born: the two then differ only in the association.
    panoptic_fusion_head=dict(score_thr={{_base_.smoke_track_score_thr}}),
)
