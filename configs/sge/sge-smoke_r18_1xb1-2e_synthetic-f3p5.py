# CPU smoke configuration of SGE, stage f3p5: the f1p7 smoke model with LaGS's tracking parts
# (../_base_/models/sge_tracking.py; the ST-Refiner at the smoke widths, as the LaGS smoke stage 2),
# initialised from the f1p7 smoke checkpoint (`load_from`, as the LaGS smoke stage 2 loads stage 1).
_base_ = [
    './sge-smoke_r18_1xb1-2e_synthetic-f1p7.py',
    '../_base_/models/sge_tracking.py',
]

load_from = 'work_dirs/sge-smoke_r18_1xb1-2e_synthetic-f1p7/epoch_2.pth'
# The refiner and the learned instance query features start fresh.
load_from_partial = dict(allow_missing={{_base_.sge_stage2_new_modules}})
# Clips of 2 no-grad warm-up frames + 3 supervised tracking frames: short for CPU (the release: 5 + 3,
# 8-frame clips).
sge_smoke_f3p5_warmup_frames = 2
sge_smoke_f3p5_supervised_frames = 3
model = dict(
    type='SGETracking',
    warmup_frames=sge_smoke_f3p5_warmup_frames,
    data_preprocessor={{_base_.sge_stage2_model.data_preprocessor}},
    decoder={{_base_.sge_stage2_model.decoder}},
    tracker={{_base_.lags_tracker}},
    # the released ST-Refiner (lags_refiner's depths, heads and FFN) at the smoke widths, as in
    # ../lags/lags-smoke_r18_1xb1-8e_synthetic-stage2.py; grid, width, classes and box range come from
    # the model
    refiner=dict(type='PFTrackRefiner', num_heads=4, ffn_dims=128),
    refiner_loss={{_base_.lags_released_refiner_loss}},
)
train_dataloader = dict(
    dataset=dict(num_frames=sge_smoke_f3p5_warmup_frames + sge_smoke_f3p5_supervised_frames)
)
# The LaGS smoke stage 2's schedule (lr 5e-4, 2 epochs, 10 warm-up iterations), clip 35 (SGE clips
# in both stages).
max_epochs = 2
lr = 5e-4
optim_wrapper = dict(optimizer=dict(lr=lr))
param_scheduler = [
    dict(
        type='LaGSOneCycleLR',
        warmup_iters=10,
        begin=0,
        end=max_epochs,
        by_epoch=True,
        convert_to_iter_based=True,
    )
]
train_cfg = dict(max_epochs=max_epochs, val_interval=max_epochs)
default_hooks = dict(checkpoint=dict(interval=max_epochs))
