# LaGS-2s, ResNet-50, Occ3D-Waymo with TrackOcc's instances (5 cameras, 256 x 704), stage 1:
# the release's recipe in float32 (no bf16 autocast; TF32 matmuls), its seed.
_base_ = [
    '../_base_/models/lags_r50.py',
    '../_base_/datasets/occ3d_waymo_panoptic.py',
    '../_base_/schedules/release_onecycle_12e_fp32.py',
    '../_base_/release_runtime.py',
]

# 16 classes (15 = free), things vehicle / pedestrian / cyclist; evaluators come with the dataset.
model = {{_base_.waymo_model}}
