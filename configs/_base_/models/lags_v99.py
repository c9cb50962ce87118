# LaGS-2s with VoVNetV2-99 on Occ3D-nuScenes: the released architecture (the authors' lags_2s-v99-*
# checkpoints), block for block, so that tools/convert_official_checkpoint.py's output loads strictly
# (docs/parity.md: every block, its official key prefix and the released-vs-paper-text options).
# Every stage is a registered module; swap one by editing its dict (e.g. `encoder` -> COTREncoder).
# The delta of ./lags_common.py (grid, classes, preprocessor, stage sizes, losses, merge) that makes
# its blocks the released ones; the CPU smoke model (configs/lags/lags-smoke_*) is it at small widths.
_base_ = ['./lags_common.py']

embed_dims = {{_base_.embed_dims}}
num_occ_classes = {{_base_.num_occ_classes}}
# The released box / position normalisation range (model.box_range: injected into the decoder's
# released head and the ST-Refiner as their pc_range).
box_range = [-51.2, -51.2, -1.0, 51.2, 51.2, 5.4]

# Released matching: dice cost eps 1e-3 (the release's InstanceMaskDiceCost default), over every
# visible voxel (num_match_points=None).
_dice_cost_eps = 1e-3
_focal_cost = dict(type='mmdet.FocalLossCost', alpha=0.25, gamma=2.0, weight=2.0)
_inst_mask_match_costs = [  # mask BCE 1 + dice 1
    dict(type='mmdet.CrossEntropyLossCost', use_sigmoid=True, weight=1.0),
    dict(type='mmdet.DiceCost', pred_act=True, eps=_dice_cost_eps, naive_dice=True, weight=1.0),
]
_sem_match_costs = [  # released semantic matcher: focal class 2 + mask BCE 5 + dice 5
    _focal_cost,
    dict(type='mmdet.CrossEntropyLossCost', use_sigmoid=True, weight=5.0),
    dict(type='mmdet.DiceCost', pred_act=True, eps=_dice_cost_eps, naive_dice=True, weight=5.0),
]
# Released Gaussian heads: 2-hidden-layer MLPs (class with LayerNorm, geometry without, feature with).
_gaussian_head = dict(num_hidden_layers=2)
# The released stream input: a query projection and the Gaussian heads.
_released_stream = dict(query_proj=dict(), head=_gaussian_head)

model = dict(
    box_range=box_range,
    # Stage 1: stages 4-5 of the VoVNet fused by the released FPN.
    img_neck=dict(type='LaGSFPN'),
    # Stages 2-3: the camera-aware depth net.
    view_transformer=dict(depth_head=dict(type='CameraAwareDepthNet')),
    # Stage 4: the first block of every pyramid stage has a 3x3x3 conv + BN shortcut (released).
    voxel_backbone=dict(shortcut_kernel=3, always_shortcut=True),
    # Stages 5-13: both streams through the released hierarchical transformer (4 layers x 9
    # post-norm ops), decoded from the penultimate layer, splatted, aggregated with the pyramid
    # (U-Net) and fused.
    encoder=dict(
        streams=dict(fine=_released_stream, coarse=_released_stream),
        transformer=dict(
            type='LaGSHierarchicalGaussianTransformer', img_channels=(embed_dims,), cross_attn_level=0
        ),
        decode_layer=-2,
        keypoint_feats='features',
        keypoint_coords='sampled',
        serialize_queries=dict(depth=8, order='hilbert'),
        merge=dict(type='LaGSVoxelAggregateFuse', out_channels=embed_dims, num_classes=num_occ_classes),
        coarse_stream='coarse',
        # Released: the Gaussian semantic loss over every voxel (mean over voxels, probabilities
        # clamped) and the dense voxel cross-entropy on the voxel predictor (camera mask), weight 10.
        loss_semantic=dict(visible_only=False, normalize='count', clamp_max=True),
        loss_voxel=dict(type='LaGSVoxelCELoss', num_classes=num_occ_classes, loss_weight=10.0),
    ),
    # Stage 14: the released dual-stream tracking head (4 layers of 12 ops).
    decoder=dict(
        dropout=0.1,
        image_level=0,
        # Released: the semantic queries classify over every class (things as regions, and free).
        semantic_classes={{_base_.semantic_classes}},
        # stage 1 (f1): instance query features start at zero; stage 2 learns them (lags_tracking.py)
        learned_query_feats=False,
        criterion=dict(
            num_match_points=None,  # released: the matching costs over every visible voxel
            inst_assigner=dict(
                match_costs=[_focal_cost, dict(type='LaGSBBox3DL1Cost', weight=0.25), *_inst_mask_match_costs]
            ),
            sem_assigner=dict(match_costs=_sem_match_costs),
        ),
    ),
    # Stage 18: released: one joint argmax over instance and semantic queries.
    panoptic_fusion_head=dict(merge_mode='joint'),
)

# The one-stream encoder of the ablations (configs/ablations/lags-1s-*): the released hierarchical
# transformer with the coarse stream removed (per layer the fine ops only: sliding-window
# self-attention, deformable image cross-attention, FFN, post-FFN; no SMSA); one layer, decoded from
# its only layer (the deeper ablations set num_layers and decode_layer=-2, the released
# penultimate-layer decoding, on top).
fine_only_encoder = dict(
    num_layers=1,
    decode_layer=-1,
    streams=dict(
        _delete_=True,
        fine=dict(level=0, in_channels=32, num_points=8192, scale_range=(0.1, 1.5), **_released_stream),
    ),
    coarse_stream=None,
)
