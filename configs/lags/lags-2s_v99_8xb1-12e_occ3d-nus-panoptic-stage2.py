# LaGS-2s, VoVNetV2-99, Occ3D-nuScenes, training stage 2: 3-frame clips (random scale / crop as released),
# tracking by attention + PF-Track refiner, initialised from the stage-1 checkpoint.
_base_ = [
    './lags-2s_v99_8xb1-12e_occ3d-nus-panoptic-stage1.py',
    '../_base_/models/lags_tracking.py',
]

load_from = 'work_dirs/lags-2s_v99_8xb1-12e_occ3d-nus-panoptic-stage1/epoch_12.pth'
# Stage 2 starts from the stage-1 checkpoint: the refiner and the learned instance query features are
# new (they start fresh).
load_from_partial = dict(allow_missing={{_base_.lags_stage2_new_modules}})
model = {{_base_.lags_stage2_model}}
train_dataloader = dict(dataset={{_base_.clip_train_dataset}})
# The release clips gradients in stage 1 only.
optim_wrapper = dict(clip_grad=None)
