"""A tiny synthetic world and a shared smoke-model inferencer for the inference tests.

2 validation scenes x ``FRAMES_PER_SCENE`` frames at 40 x 40 x 8 voxels and 6 cameras of 64 x 112 (the
smoke config's grid), written once per pytest process by ``tools/create_synthetic_data.py`` (in-process).
"""

from __future__ import annotations

import importlib.util
import os.path as osp

from tests.conftest import REPO_ROOT

SMOKE_S2 = osp.join(REPO_ROOT, 'configs', 'lags', 'lags-smoke_r18_1xb1-8e_synthetic-stage2.py')
#: A smaller smoke model (fewer queries, layers and fine Gaussians): the tests check plumbing, fast.
SMALL_MODEL = {
    'model.decoder.num_instance_queries': 10,
    'model.decoder.num_layers': 1,
    'model.encoder.num_layers': 1,
    'model.encoder.decode_layer': -1,  # the released encoder decodes its second-to-last layer
    'model.encoder.streams.fine.num_points': 256,
}
#: Frames per scene: two show tracks carried over, and keep the tests fast.
FRAMES_PER_SCENE = 2
WORLD_ARGS = [
    '--scenes', '3', '--frames', str(FRAMES_PER_SCENE), '--val-scenes', '2', '--seed', '3',
    '--grid', '40', '40', '8', '--range', '-8', '-8', '-1', '8', '8', '2.2',
    '--image-size', '64', '112', '--lidar-beams', '8', '--lidar-azimuths', '256',
]  # fmt: skip
VAL_INFOS = 'synthetic_infos_val.pkl'


def _tool(name: str):
    spec = importlib.util.spec_from_file_location(
        f'_lags_tool_{name}', osp.join(REPO_ROOT, 'tools', f'{name}.py')
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def make_world(root: str) -> str:
    """Writes the world into ``root``; returns it."""
    _tool('create_synthetic_data').main(['--out', root, *WORLD_ARGS])
    return root


def tool(name: str):
    """A module of tools/ (imported from its file)."""
    return _tool(name)


_CACHE: dict[str, object] = {}


def shared_world(tmp_path_factory) -> str:
    """The world, written once per pytest process (shared by tests/apis and tests/tools)."""
    if 'world' not in _CACHE:
        _CACHE['world'] = make_world(str(tmp_path_factory.mktemp('lags_world')))
    return _CACHE['world']


def shared_inferencer(world: str):
    """One smoke-model inferencer (fresh weights, seed 0) per pytest process."""
    if 'inferencer' not in _CACHE:
        import torch

        from lags.apis import LaGSInferencer

        torch.manual_seed(0)
        _CACHE['inferencer'] = LaGSInferencer(SMOKE_S2, device='cpu', cfg_options=dict(SMALL_MODEL))
    return _CACHE['inferencer']


def shared_online(world: str) -> list[dict]:
    """The validation frames stepped one by one by a fresh inferencer over the shared model
    (with Gaussians), once per pytest process."""
    if 'online' not in _CACHE:
        from lags.apis import LaGSInferencer

        stepper = LaGSInferencer(shared_inferencer(world).model)
        _CACHE['online'] = [stepper.step(f, return_gaussians=True) for f in val_frames(world)]
    return _CACHE['online']


def val_frames(world: str) -> list[dict]:
    """The validation frames in scene order (first of each scene flagged new_sequence)."""
    from lags.apis import scene_frames
    from lags.datasets.file_io import load_info_file

    return scene_frames(load_info_file(osp.join(world, VAL_INFOS))['data_list'], world)
