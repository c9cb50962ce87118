# CPU smoke configuration of SGE, stage f1p7: the LaGS smoke model
# (../lags/lags-smoke_r18_1xb1-30e_synthetic-stage1.py: the released architecture at small widths on the
# synthetic world) with the SGE deltas of the paper configs (../_base_/models/sge.py, docs/sge.md):
# the streaming encoder with its fine-Gaussian memory, the SGE detector, warm-up clips, the
# depth-rendering and FoV losses. Only sizes differ from the release's SGE; like the release's f1p7 it
# starts from the image backbone up (not from LaGS), gradients clipped at 35 (the smoke's).
_base_ = [
    '../lags/lags-smoke_r18_1xb1-30e_synthetic-stage1.py',
    '../_base_/models/sge.py',
]

# The smoke's fine budget (its streams.fine.num_points = 1024) split as the release splits 8192:
# 2048 / 8192 fresh at least, 6144 / 8192 kept at most.
sge_smoke_budget = 1024
sge_smoke_min_fresh = sge_smoke_budget * 2048 // 8192  # 256
sge_smoke_max_kept = sge_smoke_budget * 6144 // 8192  # 768
# The release keeps centres in its voxel range + 1 m; here the smoke grid's range
# ([-8, -8, -1, 8, 8, 2.2]) + 1 m.
sge_smoke_keep_range = [-9.0, -9.0, -2.0, 9.0, 9.0, 3.2]
# Clips of 3 no-grad warm-up frames + 1 supervised frame: short for CPU (the release: 7 + 1, 8-frame clips).
sge_smoke_f1p7_warmup_frames = 3

model = dict(
    type='SGE',
    warmup_frames=sge_smoke_f1p7_warmup_frames,
    data_preprocessor=dict(type='LaGSClipDataPreprocessor'),
    # The release's sge_encoder, key for key, with the smoke's budget split, keep range and depth window
    # (merged into the smoke's LaGS encoder: streams, widths and transformer stay the smoke's).
    encoder=dict(
        type='SGEEncoder',
        memory_stream={{_base_.sge_encoder.memory_stream}},
        decode_streams={{_base_.sge_encoder.decode_streams}},
        keypoint_feats={{_base_.sge_encoder.keypoint_feats}},
        keypoint_coords={{_base_.sge_encoder.keypoint_coords}},
        min_fresh=sge_smoke_min_fresh,
        ego_motion={{_base_.sge_feature_aware_emc}},
        pruning=dict(
            type='LaGSGaussianPruning',
            keep_range=sge_smoke_keep_range,
            min_confidence={{_base_.sge_pruning.min_confidence}},
            min_opacity={{_base_.sge_pruning.min_opacity}},
            max_kept=sge_smoke_max_kept,
            hybrid_mode={{_base_.sge_pruning.hybrid_mode}},
            temperature={{_base_.sge_pruning.temperature}},
        ),
        confidence={{_base_.sge_confidence}},
        fov_min_depth={{_base_.sge_encoder.fov_min_depth}},
        detach_memory={{_base_.sge_encoder.detach_memory}},
        # The release's render at 1/4 of the image (here 16 x 28 of 64 x 112; the release 80 x 200 of
        # 320 x 800); valid depths up to the smoke's lifting range (24.5 m, about its grid's reach, as the
        # release's 60 m is about its 40 m grid's) instead of 60 m.
        loss_gaussian_depth=dict(
            type='LaGSGaussianDepthLoss',
            loss_weight={{_base_.sge_encoder.loss_gaussian_depth.loss_weight}},
            render_scale={{_base_.sge_encoder.loss_gaussian_depth.render_scale}},
            alpha_threshold={{_base_.sge_encoder.loss_gaussian_depth.alpha_threshold}},
            depth_range=(1.0, {{_base_.depth_max}}),
        ),
        loss_gaussian_fov={{_base_.sge_encoder.loss_gaussian_fov}},
    ),
)
# Warm-up + 1 frame clips of the synthetic world without augmentation (its clip dataset); a clip at
# a scene start repeats the scene's first frame (the padded duplicates are skipped by the warm-up).
train_dataloader = dict(
    dataset=dict(
        num_frames=sge_smoke_f1p7_warmup_frames + 1,
        clip_shared_aug=False,
        pad_sequence_start=True,
        pipeline={{_base_.test_pipeline}},
    )
)
# The smoke stage 1's optimiser (lr 1e-3, clip 35) over 2 epochs with the 2-epoch smoke warm-up.
max_epochs = 2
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
