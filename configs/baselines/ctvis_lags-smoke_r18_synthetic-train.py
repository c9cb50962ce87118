# CTVIS training on the synthetic world (the stage-2-like step of the CTVIS baseline): 3-frame
# clips, every frame decoded on its own by the frozen stage-1 smoke model (the one model every
# baseline of the Table-I analogue shares), the association-embedding head trained contrastively
# (same GT id positive, others negative). Test it with the same config: the CTVIS associator then
# compares the head's embeddings. `model.frozen=()` trains the single-frame model with it (CTVIS's
# own recipe; the single-frame losses are then added).
_base_ = ['./ctvis_lags-smoke_r18_synthetic.py']

load_from = 'work_dirs/demo/stage1/epoch_30.pth'
load_from_partial = dict(allow_missing=('assoc_head.',))
model = dict(
    data_preprocessor=dict(type='LaGSClipDataPreprocessor'),
    frozen=('img_backbone', 'img_neck', 'view_transformer', 'voxel_backbone', 'encoder', 'decoder'),
    assoc_head=dict(type='CTVISEmbedHead', hidden_dims=64, out_dims=64),  # embed_dims from the decoder
    assoc_loss=dict(type='CTVISContrastiveLoss', loss_weight=1.0, temperature=1.0, normalize=False),
)
train_dataloader = dict(dataset={{_base_.clip_train_dataset}})
max_epochs = 2
lr = 5e-4
optim_wrapper = dict(optimizer=dict(lr=lr))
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
