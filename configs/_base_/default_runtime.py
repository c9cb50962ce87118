# Runtime shared by every LaGS config (mmengine / mmdet3d 1.x style).
default_scope = 'mmdet3d'
# Registers every LaGS module, also under mmdet3d's own tools/train.py (`mim train mmdet3d ...`).
custom_imports = dict(imports=['lags'], allow_failed_imports=False)
# CPU-safe distributed set-up, atomic checkpoints (lags/engine/runner.py).
runner_type = 'LaGSRunner'

default_hooks = dict(
    timer=dict(type='IterTimerHook'),
    logger=dict(type='LoggerHook', interval=50),
    param_scheduler=dict(type='ParamSchedulerHook'),
    checkpoint=dict(type='CheckpointHook', interval=1, max_keep_ckpts=3, save_last=True),
    sampler_seed=dict(type='DistSamplerSeedHook'),
    # A NaN / inf loss or gradient norm stops the run at that iteration, naming it, the loss terms
    # and the last good checkpoint; the bad step never reaches the weights (lags/engine/hooks/).
    # max_skipped_steps=N skips up to N bad steps (each logged) before stopping.
    nonfinite_guard=dict(type='LaGSNonFiniteGuardHook', max_skipped_steps=0),
)

env_cfg = dict(
    cudnn_benchmark=False,
    mp_cfg=dict(mp_start_method='fork', opencv_num_threads=0),
    # nccl on GPUs; LaGSRunner switches to gloo by itself where CUDA is absent.
    dist_cfg=dict(backend='nccl', timeout=1800),
)

log_processor = dict(type='LogProcessor', window_size=50, by_epoch=True)
log_level = 'INFO'
load_from = None
# How far a `load_from` checkpoint may differ from the model (LaGSRunner.load_checkpoint). This
# default is strict: any missing / unexpected key or shape mismatch is refused, the keys listed.
# allow_missing=('refiner.',): model keys under these prefixes may be missing and start fresh
# (stage 2 from a stage-1 checkpoint); allow_all=True is what --allow-partial-load sets.
# tools/test.py and --resume are always strict.
load_from_partial = dict(allow_missing=(), allow_all=False)
resume = False
randomness = dict(seed=0, deterministic=False)
