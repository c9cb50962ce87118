# Ablation (paper, section Ablation Studies): Decoder ablation: COTR 1-layer encoder with 1
# decoder layer (prior work's depth).
# Stage 1; train stage 2 with ./cotr-1l-dec1l_stage2.py.
_base_ = ['./cotr-1l_stage1.py']

model = dict(decoder=dict(num_layers=1))
