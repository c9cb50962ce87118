# CTVIS training on the paper's setting (LaGS-2s R50, Occ3D-nuScenes): 3-frame clips decoded by the
# frozen stage-1 model (the single-frame model all Table-I baselines share), the association-embedding
# head trained contrastively, from the stage-1 checkpoint (as the LaGS stage 2, 12 epochs). Test it
# with the same config. `model.frozen=()` trains the single-frame model with it (CTVIS's own recipe).
_base_ = ['./ctvis_lags-2s_r50_occ3d-nus-panoptic.py']

load_from_partial = dict(allow_missing=('assoc_head.',))
model = dict(
    data_preprocessor=dict(type='LaGSClipDataPreprocessor'),
    frozen=('img_backbone', 'img_neck', 'view_transformer', 'voxel_backbone', 'encoder', 'decoder'),
    assoc_head=dict(type='CTVISEmbedHead', hidden_dims=256, out_dims=256),  # embed_dims from the decoder
    assoc_loss=dict(type='CTVISContrastiveLoss', loss_weight=1.0, temperature=1.0, normalize=False),
)
train_dataloader = dict(dataset={{_base_.clip_train_dataset}})
