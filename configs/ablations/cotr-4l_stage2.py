# Ablation: COTR dense voxel encoder, 4 layers; stage 2 (3-frame clips, tracker + refiner) from
# ./cotr-4l_stage1.py.
_base_ = ['./cotr-4l_stage1.py', '../_base_/models/lags_tracking.py']

load_from = 'work_dirs/cotr-4l_stage1/epoch_12.pth'
# Stage 2 starts from the stage-1 checkpoint: the refiner and the learned instance query features are
# new (they start fresh).
load_from_partial = dict(allow_missing={{_base_.lags_stage2_new_modules}})
model = {{_base_.lags_stage2_model}}
train_dataloader = dict(dataset={{_base_.clip_train_dataset}})
