# Ablation (paper, encoder table, gray row; base of the decoder table): the COTR dense voxel encoder
# with 1 layer, i.e. the COTR variant config itself. Stage 1; stage 2: ./cotr-1l_stage2.py.
_base_ = ['../lags/lags-cotr_v99_8xb1-12e_occ3d-nus-panoptic-stage1.py']
