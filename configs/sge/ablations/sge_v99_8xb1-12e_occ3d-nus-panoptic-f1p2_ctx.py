# SGE ablation (the release's ablation ctx/nuscenes-f1p2): 2 no-grad warm-up frames + 1 supervised
# frame per training clip (f1p7: 7).
_base_ = ['../sge_v99_8xb1-12e_occ3d-nus-panoptic-f1p7.py']

model = dict(warmup_frames=2)
train_dataloader = dict(dataset=dict(num_frames=3))
