# CPU smoke configuration: the released architecture (../_base_/models/lags_v99.py, block for block)
# at small widths, on the synthetic world (`make data`: 40 x 40 x 8 grid of 0.4 m around the ego,
# 6 cameras at 64 x 112). Only sizes differ from the paper model, besides the image backbone (a
# 3-stage ResNet-18 at 16 base channels, one stride-16 level, for the released FPN). Trains stage 1
# on two CPU cores in 16 min 18 s (2880 iterations on `make data`'s 96 training frames, measured in
# `make demo`):
# `mim train mmdet3d configs/lags/lags-smoke_r18_1xb1-30e_synthetic-stage1.py --gpus 0`.
_base_ = [
    '../_base_/models/lags_v99.py',
    '../_base_/datasets/synthetic_panoptic.py',
    '../_base_/schedules/adamw_onecycle_12e.py',
    '../_base_/default_runtime.py',
]

# The paper's 0.4 m voxels over a window of the street around the ego: a car covers ~160 voxels
# (~33 camera-visible), a pedestrian ~14 (at 0.8 m over 32 m a car had 22, a pedestrian 2, and no
# instance was learned within the CPU budget). The top (2.2 m) cuts trucks and buses: the grid's extent.
grid_range = {{_base_.occ_range}}
voxel_size = [0.4, 0.4, 0.4]
embed_dims = 64
# 24 depth bins of 0.5 m: the grid's farthest corner is 11.3 m from the LiDAR.
depth_min, depth_max, num_bins = 0.25, 12.25, 24
pyramid_channels = (16, 32, 48)
pos_num_feats = 32  # sine channels per axis of every 3-D / image position encoding
# The release's box range is 1.28 x its grid's xy extent (51.2 m over 40 m; z the grid's): the same
# ratio here keeps most initial instance reference points ([0, 1] over the box range) on the grid.
box_range = [-10.24, -10.24, -1.0, 10.24, 10.24, 2.2]

model = dict(
    grid=dict(range=grid_range, voxel_size=voxel_size, frame={{_base_.grid_frame}}),
    box_range=box_range,
    img_backbone=dict(
        _delete_=True,
        type='mmdet.ResNet',
        depth=18,
        base_channels=16,
        num_stages=3,
        strides=(1, 2, 2),
        dilations=(1, 1, 1),
        out_indices=(2,),
        norm_cfg=dict(type='BN', requires_grad=True),
        norm_eval=False,
    ),
    img_neck=dict(in_channels=[64], out_channels=embed_dims),
    view_transformer=dict(
        in_channels=embed_dims,
        depth_head=dict(mid_channels=64, context_channels=32, num_blocks=1),
        loss_depth=dict(depth_min=depth_min, depth_max=depth_max, num_bins=num_bins),
        num_bins=num_bins,
        depth_min=depth_min,
        depth_max=depth_max,
    ),
    voxel_backbone=dict(in_channels=32, num_blocks=(1, 1, 1), channels=pyramid_channels),
    encoder=dict(
        streams=dict(
            fine=dict(in_channels=pyramid_channels[0], num_points=1024, scale_range=(0.1, 1.0)),
            coarse=dict(in_channels=pyramid_channels[-1], num_points=64, scale_range=(0.6, 2.0)),
        ),
        num_layers=2,
        embed_dims=embed_dims,
        transformer=dict(
            img_channels=(embed_dims,),
            num_heads=4,
            ffn_hidden=128,
            fine_window=128,
            num_points=4,
            smsa=dict(window=128),
            # position encodings at the decoder's widths (pos_num_feats, MLP 4 x embed_dims); the
            # camera rays over the lifting's depth range, as released
            query_pos=dict(num_feats=pos_num_feats),
            image_pos=dict(num_feats=pos_num_feats, hidden_dims=4 * embed_dims),
            ray_pos=dict(depth_range=(depth_min, depth_max), hidden_dims=4 * embed_dims),
        ),
        merge=dict(pyramid_channels=pyramid_channels, out_channels=embed_dims, predictor_channels=32),
    ),
    decoder=dict(
        num_instance_queries=60,
        num_semantic_queries=20,
        num_layers=2,
        embed_dims=embed_dims,
        num_heads=4,
        ffn_dims=256,
        deform_heads=4,
        deform_points=4,
        pos_num_feats=pos_num_feats,
        # The release costs the Hungarian matching over every visible voxel (num_match_points=None);
        # 4096 sampled voxels of the 12800 keep the matching cheap on CPU (the losses still cover
        # every visible voxel).
        criterion=dict(num_match_points=4096),
    ),
)

train_dataloader = dict(batch_size=1)
max_epochs = 30
lr = 1e-3
optim_wrapper = dict(type='OptimWrapper', optimizer=dict(lr=lr))
param_scheduler = [
    dict(
        type='LaGSOneCycleLR',
        warmup_iters=30,
        begin=0,
        end=max_epochs,
        by_epoch=True,
        convert_to_iter_based=True,
    )
]
train_cfg = dict(max_epochs=max_epochs, val_interval=max_epochs)
default_hooks = dict(logger=dict(interval=10), checkpoint=dict(interval=max_epochs))

# Instance score threshold of the smoke model's tracker (birth, survival, record; the stage-2 and
# Per-Frame configs read it): the release's single-frame panoptic threshold (0.2), the one every
# Table-I baseline keeps instances above. The release's tracker uses 0.4, calibrated on a model
# trained 12 epochs on nuScenes; the smoke model's focal-loss scores stay below it: after an
# 18-epoch stage 1 the queries matched to a GT instance scored median 0.45 and 90% below 0.48, so
# 0.4 kept a third of the objects out of every method that uses it (docs/tracking.md).
smoke_track_score_thr = 0.2
