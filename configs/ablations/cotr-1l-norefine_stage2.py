# Ablation (decoder table): COTR 1-layer encoder, 4 decoder layers, no spatio-temporal refiner.
# Stage 2 from the COTR 1-layer stage-1 checkpoint (./cotr-1l_stage1.py).
_base_ = ['./cotr-1l_stage2.py']

model = dict(refiner=dict(enabled=False))
