# Ablation (paper, section Ablation Studies): LaGS, one fine stream of 8192 Gaussians, 4 encoder
# layers.
# Stage 1; train stage 2 with ./lags-1s-8192-4l_stage2.py.
_base_ = ['./lags-1s-8192-1l_stage1.py']

model = dict(encoder=dict(num_layers=4, decode_layer=-2))
