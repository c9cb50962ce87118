# SGE ("Streaming Gaussian Encoding", the authors' successor of LaGS): the delta of a LaGS-2s paper
# config (docs/sge.md). The released SGE experiments compose lags/<ds>-<bb>-2s-<f1|f3> first, then
# sge/temporal/{base-adaptive, emc/feature-aware, pruning/hybrid, sampling/base, supervision/depth,
# supervision/fov, supervision/warmup}; every value below is the composed release's.
# A full config plugs the dicts in: `model = dict(type=..., encoder={{_base_.sge_encoder}})`
# (Waymo: `sge_waymo_encoder`); f3p5 configs add ./sge_tracking.py.

# Movable classes (data.labels.occupancy.movable) as Gaussian class ids (Occ3D ids, free excluded):
# nuScenes bicycle 2, bus 3, car 4, construction_vehicle 5, motorcycle 6, pedestrian 7, trailer 9,
# truck 10; Waymo vehicle 1, pedestrian 2, cyclist 4, bicycle 8, motorcycle 9.
sge_nus_movable_classes = (2, 3, 4, 5, 6, 7, 9, 10)
sge_waymo_movable_classes = (1, 2, 4, 8, 9)

# Fine-query budget (streams.fine.num_points = 8192): <= 6144 temporal + >= 2048 fresh per frame.
sge_min_fresh = 2048
sge_max_kept = 6144

# Feature-aware ego-motion compensation (emc/feature-aware): geometry by the relative pose, the
# queries updated by a FiLM-modulated MLP of the per-query displacement behind a zero-initialised gate
# (190,017 parameters, the released ego_motion_compensation).
sge_feature_aware_emc = dict(type='LaGSFeatureAwareEMC', motion_hidden_dims=64, init_scale=0.1)
# Hybrid pruning (pruning/hybrid), after the compensation: centres in the voxel range + 1 m, then
# confidence >= 0.01 or opacity >= 0.01, then at most 6144 drawn without replacement by
# max(rank(opacity), rank(confidence)).
sge_pruning = dict(
    type='LaGSGaussianPruning',
    keep_range=[-41.0, -41.0, -2.0, 41.0, 41.0, 6.4],
    min_confidence=0.01,
    min_opacity=0.01,
    max_kept=sge_max_kept,
    hybrid_mode='max',
    temperature=1.0,
)
# Opacity-based confidence with the FoV test (a centre in >= 1 camera at depth > 1 m) and the
# movable-class decay.
sge_confidence = dict(
    type='LaGSOpacityConfidence',
    alpha=0.8,
    decay_rate=0.1,
    depth_scale=20.0,
    movable_classes=sge_nus_movable_classes,
)

sge_encoder = dict(
    type='SGEEncoder',
    memory_stream='fine',
    # only the fine stream is decoded and splatted (decode_gaussian_streams: [fine]); the coarse
    # stream keeps its query projection and its transformer ops
    decode_streams=('fine',),
    # the decoder's keypoints: the raw last-layer coarse queries at their sampled voxel centres
    keypoint_feats='query',
    keypoint_coords='sampled',
    min_fresh=sge_min_fresh,
    ego_motion=sge_feature_aware_emc,
    pruning=sge_pruning,
    confidence=sge_confidence,
    fov_min_depth=1.0,
    detach_memory=True,
    # supervision/depth: expected-depth render of the decoded fine Gaussians at 1/4 resolution, L1 to
    # the min-pooled LiDAR depth where alpha > 1e-5 and depth in (1, 60) m
    loss_gaussian_depth=dict(
        type='LaGSGaussianDepthLoss',
        loss_weight=1.0,
        render_scale=0.25,
        alpha_threshold=1e-5,
        depth_range=(1.0, 60.0),
    ),
    # supervision/fov: mean opacity outside every camera's view, over the fresh Gaussians
    loss_gaussian_fov=dict(type='LaGSGaussianFoVLoss', loss_weight=0.1),
)
# Waymo: its movable classes.
sge_waymo_encoder = dict(
    sge_encoder, confidence=dict(sge_confidence, movable_classes=sge_waymo_movable_classes)
)

# 8-frame training clips of the release (supervision/warmup): f1p7 = 7 no-grad warm-up frames + 1
# supervised (f3p5 = 5 + 3: ./sge_tracking.py). With num_frames != 1 the release applies neither
# flips nor rotations (the clip pipeline of the dataset bases).
sge_clip_frames = 8
sge_f1p7_warmup_frames = 7
# What a f3p5 config starts fresh from its f1p7 checkpoint (as LaGS stage 2).
sge_stage2_new_modules = ('refiner.', 'decoder.head.inst_content.')
