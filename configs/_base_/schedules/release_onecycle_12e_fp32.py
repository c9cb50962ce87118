# The release's recipe (./release_onecycle_12e.py) in float32: the release trains and evaluates the
# Waymo models without bf16 autocast (TF32 matmuls).
_base_ = ['./release_onecycle_12e.py']

optim_wrapper = dict(type='OptimWrapper')
val_cfg = dict(autocast=None)
test_cfg = dict(autocast=None)
