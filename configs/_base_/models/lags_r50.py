# LaGS-2s with ResNet-50 (mmdet): the released lags_2s-r50-* architecture. The released FPN gives four
# 256-channel levels (strides 4, 8, 16, 32); the stride-16 level (2) is lifted and read by the coarse
# stream and the decoder, the fine stream's deformable cross-attention reads all four.
_base_ = ['./lags_v99.py']

model = dict(
    img_backbone=dict(
        _delete_=True,
        type='mmdet.ResNet',
        depth=50,
        num_stages=4,
        out_indices=(0, 1, 2, 3),
        frozen_stages=1,
        norm_cfg=dict(type='BN', requires_grad=True),
        norm_eval=True,
        style='pytorch',
    ),
    img_neck=dict(
        _delete_=True, type='LaGSFPN', in_channels=[256, 512, 1024, 2048], out_channels=256, num_outs=4
    ),
    lss_level=2,  # the stride-16 level is lifted
    encoder=dict(
        img_levels=(0, 1, 2, 3),
        transformer=dict(img_channels=(256, 256, 256, 256), cross_attn_level=2),
    ),
    decoder=dict(num_feature_levels=4, image_level=2),
)
