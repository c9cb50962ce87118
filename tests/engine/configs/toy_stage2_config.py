# The toy model with a `refiner` submodule, initialised from a checkpoint without one: what the
# stage-2 LaGS configs do with a stage-1 checkpoint (only keys under `refiner.` may be missing).
_base_ = ['./toy_config.py']

model = dict(with_refiner=True)
load_from_partial = dict(allow_missing=('refiner.',))
