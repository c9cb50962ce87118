# SGE ablation (ours, between the release's identity and feature-aware compensation): the rigid
# ego-motion compensation only (emc/geometric: centres and rotations moved, queries unchanged).
_base_ = ['../sge_v99_8xb1-12e_occ3d-nus-panoptic-f1p7.py']

model = dict(encoder=dict(ego_motion=dict(_delete_=True, type='LaGSGeometricEMC')))
