# CPU smoke configuration: every stage of LaGS at small widths, on the synthetic world
# (`make data`: 40 x 40 x 8 grid of 0.8 m, 6 cameras at 64 x 112). Trains stage 1 on two CPU cores in
# minutes: `mim train mmdet3d configs/lags/lags-smoke_r18_1xb1-36e_synthetic-stage1.py --gpus 0`.
_base_ = [
    '../_base_/models/lags_compact.py',
    '../_base_/datasets/synthetic_panoptic.py',
    '../_base_/schedules/adamw_onecycle_12e.py',
    '../_base_/default_runtime.py',
]

grid_range = [-16.0, -16.0, -1.0, 16.0, 16.0, 5.4]
voxel_size = [0.8, 0.8, 0.8]
embed_dims = 64
depth_min, depth_max, num_bins = 0.5, 24.5, 24

model = dict(
    grid=dict(range=grid_range, voxel_size=voxel_size, frame={{_base_.grid_frame}}),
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
    img_neck=dict(_delete_=True, type='mmdet.FPN', in_channels=[64], out_channels=embed_dims, num_outs=1),
    view_transformer=dict(
        in_channels=embed_dims,
        depth_head=dict(mid_channels=64, context_channels=32, num_bins=num_bins, num_blocks=1),
        loss_depth=dict(depth_min=depth_min, depth_max=depth_max, num_bins=num_bins),
        num_bins=num_bins,
        depth_min=depth_min,
        depth_max=depth_max,
    ),
    voxel_backbone=dict(in_channels=32, num_blocks=(1, 1, 1), channels=(16, 32, 48)),
    encoder=dict(
        streams=dict(
            fine=dict(
                in_channels=16,
                num_points=1024,
                scale_range=(0.1, 1.0),
                layer=dict(
                    num_heads=4, window=128, ffn_channels=128, sca_cfg=dict(num_heads=4, num_points=4)
                ),
            ),
            coarse=dict(
                in_channels=48,
                num_points=64,
                scale_range=(0.6, 2.0),
                layer=dict(num_heads=4, ffn_channels=128),
            ),
        ),
        num_layers=2,
        embed_dims=embed_dims,
        smsa=dict(num_heads=4, window=128),
        merge=dict(pyramid_channels=(16, 32, 48), decoder_channels=(embed_dims, 32, 48)),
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
        pos_num_feats=32,
        criterion=dict(num_match_points=4096),
    ),
)

train_dataloader = dict(batch_size=1)
max_epochs = 36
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
