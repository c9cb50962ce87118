# Ablation (paper, section Ablation Studies): COTR dense voxel encoder, 4 layers.
# Stage 1; train stage 2 with ./cotr-4l_stage2.py.
_base_ = ['./cotr-1l_stage1.py']

model = dict(encoder=dict(num_layers=4))
