# LaGS with the compact blocks: every stage of the paper at its published widths, in this package's own
# compact design (single-linear Gaussian heads, pre-norm stream layers, U-Net merge, compact
# refiner). It is the base of the CPU smoke model (configs/lags/lags-smoke_*), which trains in
# minutes; the paper configs use ./lags_v99.py, the released architecture block for block
# (docs/parity.md lists what differs). Both are deltas of ./lags_common.py.
_base_ = ['./lags_common.py']

embed_dims = {{_base_.embed_dims}}
num_cams = {{_base_.num_cams}}

# Matching costs: class focal 2 + box L1 0.25 for the instances, then mask BCE 1 + dice 1 (eps 1),
# the mask costs for both query kinds.
_mask_match_costs = [
    dict(type='mmdet.CrossEntropyLossCost', use_sigmoid=True, weight=1.0),
    dict(type='mmdet.DiceCost', pred_act=True, eps=1.0, naive_dice=True, weight=1.0),
]
_inst_match_costs = [
    dict(type='mmdet.FocalLossCost', alpha=0.25, gamma=2.0, weight=2.0),
    dict(type='LaGSBBox3DL1Cost', weight=0.25),
    *_mask_match_costs,
]

model = dict(
    # Stage 1: the CP-FPN.
    img_neck=dict(type='LaGSCPFPN'),
    # Stages 2-3: the compact depth head.
    view_transformer=dict(depth_head=dict(type='LaGSDepthHead', num_bins=92)),
    # Stages 5-13: pre-norm stream layers, SMSA between the streams, U-Net merge.
    encoder=dict(
        streams=dict(
            fine=dict(layer={{_base_.fine_stream_layer}}),
            coarse=dict(
                layer=dict(type='LaGSCoarseStreamLayer', num_heads=8, ffn_channels=512, num_cams=num_cams)
            ),
        ),
        smsa=dict(num_heads=8, window=1024),
        merge=dict(decoder_channels=(embed_dims, 64, 96)),
    ),
    decoder=dict(
        criterion=dict(
            num_match_points=12544,  # Mask2Former's point count for the matching costs
            inst_assigner=dict(match_costs=_inst_match_costs),
            sem_assigner=dict(match_costs=_mask_match_costs),
        ),
    ),
)
