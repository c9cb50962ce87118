# What every LaGS model shares, whatever its blocks: the voxel grid, the classes, the image
# normalisation, the stage sizes (image backbone, lifting, voxel pyramid, Gaussian streams, queries),
# the splatting, the decoder's losses, the panoptic merge and the seeded test-time sampling.
# It does not build on its own: the blocks (image neck, depth head, stream layers, merge, matching
# costs) are a variant's, stated as deltas in
#   ./lags_v99.py      the released architecture, block for block (paper configs; ./lags_r50.py on it)
# (the CPU smoke model, configs/lags/lags-smoke_*, is ./lags_v99.py at small widths).
# `model.grid` is the one description of the voxel grid: the detector hands it to every stage.
grid_range = [-40.0, -40.0, -1.0, 40.0, 40.0, 5.4]
voxel_size = [0.4, 0.4, 0.4]
embed_dims = 256
num_cams = 6
num_occ_classes = 18  # 0 others ... 16 vegetation, 17 free
free_label = 17
# Instance logit k is Occ3D class thing_classes[k]: the release orders its instance logits (and the
# ST-Refiner's) as its detection classes car, truck, bus, trailer, motorcycle, bicycle, pedestrian,
# construction_vehicle, traffic_cone, barrier (config/experiment/lags/data/nuscenes-occupancy.yaml);
# the synthetic world uses the Occ3D-nuScenes classes.
thing_classes = (4, 10, 3, 9, 6, 2, 7, 5, 8, 1)
stuff_classes = (0, 11, 12, 13, 14, 15, 16)
# Every class (things, stuff and free): the released semantic queries classify over all of them.
semantic_classes = tuple(range(num_occ_classes))

# Loss building blocks of the decoder criterion (the weights are set below); the matching costs are
# the variant's.
_focal_loss = dict(type='mmdet.FocalLoss', use_sigmoid=True, gamma=2.0, alpha=0.25)
_mask_bce_loss = dict(type='mmdet.CrossEntropyLoss', use_sigmoid=True)
_dice_loss = dict(type='mmdet.DiceLoss', use_sigmoid=True, activate=True, naive_dice=True, eps=1.0)

model = dict(
    type='LaGS',
    # 'lidar': grid, labels and GT boxes in the LiDAR frame; the Occ3D-nuScenes configs use 'ego'
    # (it must equal the pipeline's LaGSGridFrame frame; the model checks it on every sample).
    grid=dict(range=grid_range, voxel_size=voxel_size, frame='lidar'),
    # Released: the network sees B, G, R (the loader's mmcv order, not flipped), normalised with the
    # B, G, R mean / std, padded to a multiple of 32 with 0 after normalisation (docs/frontend.md).
    data_preprocessor=dict(
        type='Det3DDataPreprocessor',
        mean=[103.53, 116.28, 123.675],
        std=[57.375, 57.12, 58.395],
        bgr_to_rgb=False,
        pad_size_divisor=32,
    ),
    # Stage 1: VoVNetV2-99 (eSE); stages 4-5 fused by the variant's FPN into one 256-channel level.
    img_backbone=dict(type='VoVNetV2', depth=99, out_indices=(2, 3), frozen_stages=-1, norm_eval=True),
    img_neck=dict(in_channels=[768, 1024], out_channels=embed_dims, num_outs=1),
    lss_level=0,
    # Stages 2-3: the variant's depth head (92 bins over [1, 45] m) + LSS lifting into 200 x 200 x 16.
    view_transformer=dict(
        type='LSSViewTransformer',
        in_channels=embed_dims,
        depth_head=dict(mid_channels=256, context_channels=256),
        loss_depth=dict(type='LaGSDepthLoss', loss_weight=1.0),
        num_bins=92,
        depth_min=1.0,
        depth_max=45.0,
        downsample=16,
        # the released lifting: rays through each feature cell's top-left corner, points at the bin
        # starts, voxel index by truncation toward zero (docs/frontend.md, 'Geometry')
        cell_anchor='corner',
        bin_anchor='start',
        voxel_rounding='trunc',
    ),
    # Stage 4: 3D ResNet pyramid V0 (32, 200, 200, 16), V1 (64, 100, 100, 8), V2 (96, 50, 50, 4).
    voxel_backbone=dict(
        type='VoxelFPN', in_channels=256, num_blocks=(1, 2, 4), channels=(32, 64, 96), strides=(1, 2, 2)
    ),
    # Stages 5-13: fine (8192 Gaussians from V0) and coarse (512 from V2) streams, 4 layers, splatted
    # and merged with the voxel pyramid.
    encoder=dict(
        type='LatentGaussianEncoder',
        streams=dict(
            fine=dict(level=0, in_channels=32, num_points=8192, scale_range=(0.1, 1.5)),
            coarse=dict(level=2, in_channels=96, num_points=512, scale_range=(1.0, 3.0)),
        ),
        num_layers=4,
        embed_dims=embed_dims,
        num_classes=num_occ_classes,
        free_class=free_label,
        img_levels=(0,),
        splatter=dict(
            # Released vsplat3d: every voxel of the cube of radius max(1, ceil(3 s_max / voxel))
            # counts (no Mahalanobis cutoff), features 0 where the weight sum <= 1e-8, Gaussians of
            # opacity <= 0 dropped.
            cutoff=None,
            scale_multiplier=3.0,
            min_radius=1,
            weight_eps=1e-8,
            opacity_threshold=0.0,
        ),
        merge=dict(pyramid_channels=(32, 64, 96)),
        loss_semantic=dict(type='GaussianSemanticLoss', loss_weight=10.0, free_weight=0.25),
    ),
    # Stage 14: 500 instance + 100 semantic queries, 4 layers, Hungarian matching + deep supervision.
    decoder=dict(
        type='TrackOccDecoder',
        num_instance_queries=500,
        num_semantic_queries=100,
        num_layers=4,
        embed_dims=embed_dims,
        num_heads=8,
        ffn_dims=1024,
        deform_heads=8,
        deform_points=4,
        num_feature_levels=1,
        thing_classes=thing_classes,
        stuff_classes=stuff_classes,
        free_label=free_label,
        criterion=dict(
            type='LaGSPanopticCriterion',
            box_code_weights=[1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2],  # PETR: velocity 0.2
            inst_cls_loss=dict(_focal_loss, loss_weight=2.0),
            inst_box_loss=dict(type='mmdet.L1Loss', loss_weight=0.25),
            # mmdet's sigmoid CrossEntropyLoss passes class_weight to BCE as its positive weight.
            inst_mask_loss=dict(_mask_bce_loss, class_weight=[8.0], loss_weight=100.0),
            inst_dice_loss=dict(_dice_loss, loss_weight=5.0),
            sem_cls_loss=dict(_focal_loss, loss_weight=2.0),
            sem_mask_loss=dict(_mask_bce_loss, class_weight=None, loss_weight=5.0),
            sem_dice_loss=dict(_dice_loss, loss_weight=5.0),
            inst_assigner=dict(type='LaGSHungarianAssigner3D'),
            sem_assigner=dict(type='LaGSHungarianAssigner3D'),
        ),
    ),
    # Stage 18: the inference merge; its classes come from the decoder.
    panoptic_fusion_head=dict(
        type='LaGSPanopticFusionHead',
        score_thr=0.2,
        sem_score_thr=0.2,
        mask_thr=0.5,
        stuff_mask_thr=0.5,
        overlap_thr=0.0,  # released: drops only queries that paint nothing (no 0.8-style filter)
    ),
)

# Test-time Gaussian sampling from fixed seeds (VoxelToGaussianSampler.test_seed): the baselines of
# Table I (configs/baselines/) share one single-frame model, and with this their single-frame outputs
# are equal in every column whatever else drew from the global generator (CTVIS builds a head).
seeded_test_sampling = dict(
    streams=dict(fine=dict(sampler=dict(test_seed=0)), coarse=dict(sampler=dict(test_seed=1)))
)
