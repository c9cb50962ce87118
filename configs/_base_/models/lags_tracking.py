# Tracking parts of LaGS (stages 15-17, training stage 2): runtime tracker, PF-Track refiner and its
# losses. Stage-2 configs add this base and plug the three dicts into `model` (see
# configs/lags/*-stage2.py); the clip-aware data preprocessor replaces Det3DDataPreprocessor.
# The release's bookkeeping (base.yaml + base-tracking.yaml): refined outputs recorded where the
# refined score >= 0.4, tracks active / born where > 0.4, reported where > 0.2, kept while fewer
# than 7 consecutive inactive frames; box output: the best 150 reported. Ids restart per sequence
# from 1: ours = the release's id + 1 (pano_inst 0 = no instance).
lags_tracker = dict(
    type='LaGSRuntimeTracker',
    birth_score_thr=0.4,
    track_score_thr=0.4,
    record_score_thr=0.4,
    output_score_thr=0.2,
    max_age_since_update=7,
    shifted_score=0.01,
    first_id=1,
    max_reported_boxes=150,
    post_center_range=[-61.2, -61.2, -10.0, 61.2, 61.2, 10.0],
    use_future_motion=True,
)
# grid / embed_dims / num_classes / pc_range (model.box_range) come from the model. The released ST-Refiner
# (PF-Track's spatio-temporal reasoner: history, spatial and future transformers of 2 layers each,
# FFN 1024, 2-layer heads; boxes normalised over the released box range).
lags_refiner = dict(
    type='PFTrackRefiner',
    num_heads=8,
    ffn_dims=1024,
    num_history=3,
    num_future=8,
    num_history_layers=2,
    num_future_layers=2,
    num_reg_fcs=2,
    dropout=0.1,
    enabled=True,  # False: the refiner ablation
)
# PF-Track's memory-bank (class + box) and trajectory losses; thing classes come from the decoder.
lags_refiner_loss = dict(
    type='PFTrackRefinerLoss',
    cls_loss=dict(type='mmdet.FocalLoss', use_sigmoid=True, gamma=2.0, alpha=0.25, loss_weight=2.0),
    box_loss=dict(type='mmdet.L1Loss', loss_weight=0.25),
    traj_loss=dict(type='mmdet.L1Loss', loss_weight=0.5),
    box_code_weights=[1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2],
)
# The release averages the masked trajectory L1 over every (query, step, xy) value.
lags_released_refiner_loss = dict(lags_refiner_loss, traj_normalizer='all_values')
# The stage-2 model delta shared by every stage-2 paper config: clips, tracker, refiner and its losses,
# and the learned instance query features of the released stage 2 (query_feat_embedding).
lags_stage2_model = dict(
    type='LaGSTracking',
    data_preprocessor=dict(type='LaGSClipDataPreprocessor'),
    decoder=dict(learned_query_feats=True),
    tracker=lags_tracker,
    refiner=lags_refiner,
    refiner_loss=lags_released_refiner_loss,
)
# What a stage-2 paper config starts fresh when it loads its stage-1 checkpoint.
lags_stage2_new_modules = ('refiner.', 'decoder.head.inst_content.')
