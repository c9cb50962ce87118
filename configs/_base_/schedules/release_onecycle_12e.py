# The training recipe of the authors' release (config/experiment/lags/optimizer/default.yaml and the
# per-experiment files), both stages and both datasets: 12 epochs, 8 GPUs x 1 sample. The optimiser,
# clipping and batch are the paper's (./adamw_onecycle_12e.py, inherited); the schedule, EMA, SyncBN
# and the evaluation precision are the release's (set here).
# - AdamW lr 2e-4 (image backbone 2e-5 via lr_mult), weight decay 0.01, gradient clipping 35 (the
#   release clips in stage 1 only: stage-2 configs set `optim_wrapper = dict(clip_grad=None)`).
# - OneCycle stepped once per EPOCH: total_steps = max_epochs + 1, pct_start = 1 / max_epochs (so the
#   rising phase is a single step and epoch 0 runs at the peak), cosine, div_factor 1 (starts at the
#   peak), final_div_factor 1e3, each parameter group peaking at its own lr.
# - chained with a linear warm-up over the first 500 ITERATIONS from 1/3 of the lr: mmengine's
#   LinearLR multiplies the current lr, and its factor reaches 1 at step end - begin - 1, so `end` is
#   warmup_iters + 1 for the release's torch LinearLR(total_iters=500).
# - EMA of the weights AND buffers (BN statistics), decay 0.999, from step 3000 on, via mmengine's
#   EMAHook (momentum = 1 - decay). mmengine copies the weights into the average while
#   `iter + 1 < begin_iter` and copies once more on the first update, so begin_iter = 3001 makes the
#   first averaging step iteration 3001 after a copy at iteration 3000 (0-based), as the release's
#   EMAWeightAveraging(update_starting_at_step=3000) does.
# - SyncBN when distributed (mmengine converts the model when `sync_bn` is set and DDP is on).
# The seed (3407) and cudnn benchmark of the release are the runtime's: ../release_runtime.py (the
# paper configs use it in place of ../default_runtime.py). ./release_onecycle_12e_fp32.py: float32.
_base_ = ['./adamw_onecycle_12e.py']

max_epochs = 12  # as the base; restated for the train loop and the OneCycle below
warmup_iters = 500
warmup_start_factor = 1.0 / 3.0
onecycle_div_factor = 1.0
onecycle_final_div_factor = 1e3
ema_decay = 0.999
ema_begin_iter = 3000

param_scheduler = [
    # epoch-based: ParamSchedulerHook steps it after every epoch (the release's `Stepped` wrapper)
    dict(
        type='LaGSOneCycleLR',
        total_steps=max_epochs + 1,
        pct_start=1.0 / max_epochs,
        anneal_strategy='cos',
        div_factor=onecycle_div_factor,
        final_div_factor=onecycle_final_div_factor,
        begin=0,
        end=max_epochs,
        by_epoch=True,
    ),
    # iteration-based, chained on top (multiplies the lr the OneCycle set)
    dict(
        type='LinearLR',
        start_factor=warmup_start_factor,
        end_factor=1.0,
        begin=0,
        end=warmup_iters + 1,
        by_epoch=False,
    ),
]

custom_hooks = [
    dict(
        type='EMAHook',
        ema_type='ExponentialMovingAverage',
        momentum=1.0 - ema_decay,
        update_buffers=True,
        begin_iter=ema_begin_iter + 1,
    )
]

sync_bn = 'torch'

train_cfg = dict(type='EpochBasedTrainLoop', max_epochs=max_epochs, val_interval=max_epochs)
# The release evaluates as it trains: Lightning's bf16-mixed (every forward under bf16 autocast, so
# mask logits and scores are bf16 before their thresholds) with TF32 matmuls (float32_matmul_precision
# high), on GPUs. On CPU these loops run in float32 (`devices`): CPU runs of the paper configs are
# checks against float32 references. Waymo: ./release_onecycle_12e_fp32.py (the release runs it in fp32).
release_eval_precision = dict(autocast='bf16', float32_matmul_precision='high', devices=('cuda',))
val_cfg = dict(type='LaGSValLoop', **release_eval_precision)
test_cfg = dict(type='LaGSTestLoop', **release_eval_precision)
