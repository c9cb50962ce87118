# Baseline of the synthetic Table-I analogue (`make demo`) on the shared stage-1 smoke model:
# CTVIS: MinVIS matching against a momentum-averaged memory bank of track embeddings.
_base_ = ['../lags/lags-smoke_r18_1xb1-30e_synthetic-stage1.py']

load_from = 'work_dirs/demo/stage1/epoch_30.pth'
model = dict(
    type='LaGSAssociationTracker',
    tracker=dict(type='LaGSCTVISAssociator', sim_thr=0.85, momentum=0.8, max_age=5),
    encoder={{_base_.seeded_test_sampling}},
)
