# CPU smoke configuration, training stage 2 on 3-frame clips of the synthetic world, initialised
# from the stage-1 smoke checkpoint (`make demo` passes load_from): the released stage 2
# (../_base_/models/lags_tracking.py) with the ST-Refiner at the smoke widths.
_base_ = [
    './lags-smoke_r18_1xb1-30e_synthetic-stage1.py',
    '../_base_/models/lags_tracking.py',
]

load_from = 'work_dirs/demo/stage1/epoch_30.pth'
# Stage 2 starts from the stage-1 checkpoint: the refiner and the learned instance query features
# are new (they start fresh).
load_from_partial = dict(allow_missing={{_base_.lags_stage2_new_modules}})
model = dict(
    type='LaGSTracking',
    data_preprocessor=dict(type='LaGSClipDataPreprocessor'),
    # the released stage 2 learns the instance query features
    decoder={{_base_.lags_stage2_model.decoder}},
    # the release's tracker rules with the smoke model's score threshold (stage-1 config)
    tracker=dict(
        type='LaGSRuntimeTracker',
        birth_score_thr={{_base_.smoke_track_score_thr}},
        track_score_thr={{_base_.smoke_track_score_thr}},
        record_score_thr={{_base_.smoke_track_score_thr}},
        output_score_thr={{_base_.lags_tracker.output_score_thr}},
        max_age_since_update={{_base_.lags_tracker.max_age_since_update}},
        shifted_score={{_base_.lags_tracker.shifted_score}},
        first_id={{_base_.lags_tracker.first_id}},
        max_reported_boxes={{_base_.lags_tracker.max_reported_boxes}},
        post_center_range={{_base_.lags_tracker.post_center_range}},
        use_future_motion={{_base_.lags_tracker.use_future_motion}},
        # not in the release: no second id on an object a track already holds (a fresh detection
        # within 2 m of an active track is not born; vehicles in adjacent lanes are 3.5 m apart)
        birth_min_distance=2.0,
    ),
    # the released ST-Refiner (lags_refiner's depths, heads and FFN) at the smoke widths; grid, width,
    # classes and box range come from the model
    # identity_start: the short CPU stage 2 starts the refiner as the identity on the decoder's
    # scores, reference points and motion (no fresh branch moves or drops a track)
    refiner=dict(type='PFTrackRefiner', num_heads=4, ffn_dims=128, identity_start=True),
    refiner_loss={{_base_.lags_released_refiner_loss}},
)
train_dataloader = dict(dataset={{_base_.clip_train_dataset}})
max_epochs = 8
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
