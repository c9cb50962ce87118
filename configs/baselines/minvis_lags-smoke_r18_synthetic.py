# Baseline of the synthetic Table-I analogue (`make demo`) on the shared stage-1 smoke model:
# MinVIS: Hungarian on the cosine similarity of decoded instance-query embeddings, previous frame.
_base_ = ['../lags/lags-smoke_r18_1xb1-30e_synthetic-stage1.py']

load_from = 'work_dirs/demo/stage1/epoch_30.pth'
model = dict(
    type='LaGSAssociationTracker',
    tracker=dict(type='LaGSMinVISAssociator', sim_thr=0.85, max_age=1),
    encoder={{_base_.seeded_test_sampling}},
)
