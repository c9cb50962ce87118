# The SGE f3p5 stage (tracking, stage 2) delta: LaGS's tracking parts (./lags_tracking.py: runtime
# tracker, PF-Track refiner and its losses, learned instance query features) on the streaming model.
_base_ = ['./lags_tracking.py']

# 8-frame clips = 5 no-grad warm-up frames + 3 supervised tracking frames (supervision/warmup).
sge_f3p5_warmup_frames = 5
sge_stage2_model = dict(
    type='SGETracking',
    warmup_frames=sge_f3p5_warmup_frames,
    data_preprocessor=dict(type='LaGSClipDataPreprocessor'),
    decoder=dict(learned_query_feats=True),
    tracker={{_base_.lags_tracker}},
    refiner={{_base_.lags_refiner}},
    refiner_loss={{_base_.lags_released_refiner_loss}},
)
