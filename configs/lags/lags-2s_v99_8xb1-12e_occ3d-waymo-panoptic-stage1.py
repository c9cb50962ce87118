# LaGS-2s, VoVNetV2-99, Occ3D-Waymo with TrackOcc's instances (5 cameras, 256 x 704), stage 1.
_base_ = [
    '../_base_/models/lags_v99.py',
    '../_base_/datasets/occ3d_waymo_panoptic.py',
    '../_base_/schedules/release_onecycle_12e.py',
    '../_base_/default_runtime.py',
]

# 16 classes (15 = free), things vehicle / pedestrian / cyclist; evaluators come with the dataset.
model = {{_base_.waymo_model}}

# The release's seed and cudnn autotuning (the schedule base brings its optimiser, OneCycle + warm-up,
# EMA of weights and BN statistics, and SyncBN).
randomness = dict(seed=3407, deterministic=False)
env_cfg = dict(cudnn_benchmark=True)
# The release trains and evaluates the Waymo models in float32 (no bf16 autocast; TF32 matmuls).
optim_wrapper = dict(type='OptimWrapper')
val_cfg = dict(autocast=None)
test_cfg = dict(autocast=None)
