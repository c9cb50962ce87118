# Baseline of Table I on the paper's setting (LaGS-2s R50, Occ3D-nuScenes), single-frame model:
# MinVIS: Hungarian on the cosine similarity of decoded instance-query embeddings, previous frame.
# Test (docs/baselines.md): python tools/test.py \
#   configs/baselines/minvis_lags-2s_r50_occ3d-nus-panoptic.py CKPT
_base_ = ['../lags/lags-2s_r50_8xb1-12e_occ3d-nus-panoptic-stage1.py']

load_from = 'work_dirs/lags-2s_r50_8xb1-12e_occ3d-nus-panoptic-stage1/epoch_12.pth'
model = dict(
    type='LaGSAssociationTracker',
    tracker=dict(type='LaGSMinVISAssociator', sim_thr=0.85, max_age=1),
    encoder={{_base_.seeded_test_sampling}},
)
