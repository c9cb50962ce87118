# SGE ablation (the release's ablation nuscenes-f1p7-no_emc-no_ds): neither ego-motion compensation
# nor depth-rendering supervision.
_base_ = ['./sge_v99_8xb1-12e_occ3d-nus-panoptic-f1p7_no-emc.py']

model = dict(encoder=dict(loss_gaussian_depth=None))
