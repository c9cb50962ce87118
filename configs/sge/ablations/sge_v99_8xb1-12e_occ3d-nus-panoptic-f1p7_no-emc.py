# SGE ablation (the release's ablation nuscenes-f1p7-no_emc): no ego-motion compensation
# (emc/identity): the remembered Gaussians keep the previous frame's coordinates and queries.
_base_ = ['../sge_v99_8xb1-12e_occ3d-nus-panoptic-f1p7.py']

model = dict(encoder=dict(ego_motion=dict(_delete_=True, type='LaGSIdentityEMC')))
