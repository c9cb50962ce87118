# Ablation (paper, section Ablation Studies): LaGS, one fine stream of 8192 Gaussians, 1 encoder
# layer.
# Stage 1; train stage 2 with ./lags-1s-8192-1l_stage2.py. The other one-stream ablations inherit
# it.
_base_ = ['../lags/lags-2s_v99_8xb1-12e_occ3d-nus-panoptic-stage1.py']

model = dict(
    # Only the fine stream (lags_v99.py fine_only_encoder): no coarse Gaussians, so no SMSA and no
    # Gaussian cross-attention.
    encoder={{_base_.fine_only_encoder}},
    decoder=dict(with_gaussian_attn=False),
)
