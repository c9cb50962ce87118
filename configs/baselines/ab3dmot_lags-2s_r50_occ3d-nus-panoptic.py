# Baseline of Table I on the paper's setting (LaGS-2s R50, Occ3D-nuScenes), single-frame model:
# AB3DMOT: Kalman-filtered 3D boxes fitted to the instances, Hungarian on 3D IoU.
# Test (docs/baselines.md): python tools/test.py \
#   configs/baselines/ab3dmot_lags-2s_r50_occ3d-nus-panoptic.py CKPT
_base_ = ['../lags/lags-2s_r50_8xb1-12e_occ3d-nus-panoptic-stage1.py']

load_from = 'work_dirs/lags-2s_r50_8xb1-12e_occ3d-nus-panoptic-stage1/epoch_12.pth'
model = dict(
    type='LaGSAssociationTracker',
    tracker=dict(type='LaGSAB3DMOTAssociator', match_thr=0.01, use_giou=False, min_hits=1, max_age=2),
    encoder={{_base_.seeded_test_sampling}},
)
