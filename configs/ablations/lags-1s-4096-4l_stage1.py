# Ablation (paper, section Ablation Studies): LaGS, one fine stream of 4096 Gaussians, 4 encoder
# layers.
# Stage 1; train stage 2 with ./lags-1s-4096-4l_stage2.py.
_base_ = ['./lags-1s-8192-4l_stage1.py']

model = dict(encoder=dict(streams=dict(fine=dict(num_points=4096))))
