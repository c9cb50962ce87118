# Baseline of the synthetic Table-I analogue (`make demo`) on the shared stage-1 smoke model:
# AB3DMOT: Kalman-filtered 3D boxes fitted to the instances, Hungarian on 3D IoU.
_base_ = ['../lags/lags-smoke_r18_1xb1-30e_synthetic-stage1.py']

load_from = 'work_dirs/demo/stage1/epoch_30.pth'
model = dict(
    type='LaGSAssociationTracker',
    tracker=dict(type='LaGSAB3DMOTAssociator', match_thr=0.01, use_giou=False, min_hits=1, max_age=2),
    encoder={{_base_.seeded_test_sampling}},
)
