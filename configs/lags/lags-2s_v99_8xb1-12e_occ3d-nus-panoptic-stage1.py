# LaGS-2s, VoVNetV2-99, Occ3D-nuScenes, training stage 1 (single frames, image augmentation):
# AdamW 2e-4 (backbone 2e-5), wd 0.01, OneCycle + 500 warm-up iterations, clip 35, bf16, 8 x 1, 12 epochs.
_base_ = [
    '../_base_/models/lags_v99.py',
    '../_base_/datasets/occ3d_nuscenes_panoptic.py',
    '../_base_/schedules/release_onecycle_12e.py',
    '../_base_/default_runtime.py',
]

# Occ3D-nuScenes labels live in the ego frame (tools/create_data.py nuscenes --occ-frame ego).
model = dict(grid=dict(frame={{_base_.grid_frame}}))

val_evaluator = dict(type='Occ4DPanopticMetric', regions=('visible',))
test_evaluator = dict(type='Occ4DPanopticMetric', regions=('visible', 'occupied'))

# The release's seed and cudnn autotuning (the schedule base brings its optimiser, OneCycle + warm-up,
# EMA of weights and BN statistics, and SyncBN).
randomness = dict(seed=3407, deterministic=False)
env_cfg = dict(cudnn_benchmark=True)
