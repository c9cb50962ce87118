# Baseline of the synthetic Table-I analogue (`make demo`) on the shared stage-1 smoke model:
# Per-Frame: fresh ids every frame (the floor of Table I).
_base_ = ['../lags/lags-smoke_r18_1xb1-30e_synthetic-stage1.py']

load_from = 'work_dirs/demo/stage1/epoch_30.pth'
model = dict(
    type='LaGSAssociationTracker',
    tracker=dict(type='LaGSPerFrameAssociator'),
    encoder={{_base_.seeded_test_sampling}},
)
