# SGE, VoVNetV2-99, Occ3D-Waymo, stage f1p7 (the release's sge/waymo-v99-f1p7): the LaGS-2s stage-1 model
# with the streaming fine-Gaussian memory (docs/sge.md), trained on 8-frame clips of 7 no-grad
# warm-up frames + 1 supervised frame; the LaGS-2s schedule (AdamW 2e-4, OneCycle, clip 35, 12
# epochs, EMA). Like LaGS stage 1 it starts from the pretrained image backbone, not from LaGS.
_base_ = [
    '../lags/lags-2s_v99_8xb1-12e_occ3d-waymo-panoptic-stage1.py',
    '../_base_/models/sge.py',
]

model = dict(
    type='SGE',
    warmup_frames={{_base_.sge_f1p7_warmup_frames}},
    data_preprocessor=dict(type='LaGSClipDataPreprocessor'),
    encoder={{_base_.sge_waymo_encoder}},
)
# 8-frame clips without flips / rotations (the release's clip pipeline); a clip at a scene start
# repeats the scene's first frame (the padded duplicates are skipped by the warm-up).
train_dataloader = dict(
    dataset=dict(
        num_frames={{_base_.sge_clip_frames}},
        clip_shared_aug=True,
        pad_sequence_start=True,
        pipeline={{_base_.clip_train_pipeline}},
    )
)
