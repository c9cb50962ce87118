# The runtime of the paper configs: ./default_runtime.py with the release's seed and cudnn autotuning
# (both keys are default_runtime.py's, so they are set here, on top of it, not by a sibling base).
_base_ = ['./default_runtime.py']

randomness = dict(seed=3407, deterministic=False)
env_cfg = dict(cudnn_benchmark=True)
