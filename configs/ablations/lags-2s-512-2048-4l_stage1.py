# Ablation (paper, section Ablation Studies): LaGS-2s, {512 coarse, 2048 fine} Gaussians, 4
# encoder layers.
# Stage 1; train stage 2 with ./lags-2s-512-2048-4l_stage2.py.
_base_ = ['../lags/lags-2s_v99_8xb1-12e_occ3d-nus-panoptic-stage1.py']

model = dict(encoder=dict(streams=dict(fine=dict(num_points=2048))))
