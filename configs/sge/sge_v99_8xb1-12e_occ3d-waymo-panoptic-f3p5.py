# SGE, VoVNetV2-99, Occ3D-Waymo, stage f3p5 (the release's sge/waymo-v99-f3p5): 8-frame clips of 5 no-grad
# warm-up frames + 3 supervised tracking frames, tracking by attention + the PF-Track refiner,
# initialised from the f1p7 checkpoint (its EMA weights); per-frame backward, gradients clipped at 35.
_base_ = [
    './sge_v99_8xb1-12e_occ3d-waymo-panoptic-f1p7.py',
    '../_base_/models/sge_tracking.py',
]

load_from = 'work_dirs/sge_v99_8xb1-12e_occ3d-waymo-panoptic-f1p7/epoch_12.pth'
# The refiner and the learned instance query features start fresh.
load_from_partial = dict(allow_missing={{_base_.sge_stage2_new_modules}})
model = {{_base_.sge_stage2_model}}
