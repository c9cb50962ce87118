"""``tools/test.py`` over a scene and the online inferencer stepping its frames give the same volumes.

Both run the same checkpoint with the samplers' ``test_seed`` set: the test-time Gaussian sampling then
does not depend on what else drew from torch's global generator (the runner, the dataloader), so the
two paths agree exactly, without seeding either by hand.
"""

from __future__ import annotations

import numpy as np
import torch

from lags.apis import LaGSInferencer
from lags.evaluation.functional.prediction_io import load_prediction, prediction_path
from tests.apis.world import SMALL_MODEL, SMOKE_S2, VAL_INFOS, shared_inferencer, shared_world, val_frames
from tests.conftest import PYTHON, REPO_ROOT, run_cli

SEEDED = {
    **SMALL_MODEL,
    'model.encoder.streams.fine.sampler.test_seed': 0,
    'model.encoder.streams.coarse.sampler.test_seed': 1,
}


def test_tools_test_predictions_equal_the_online_steps(tmp_path_factory, tmp_path):
    world = shared_world(tmp_path_factory)
    ckpt = tmp_path / 'smoke.pth'
    torch.save({'state_dict': shared_inferencer(world).model.state_dict()}, ckpt)
    pred_dir = tmp_path / 'pred'
    options = [f'{k}={v}' for k, v in SEEDED.items()]
    options += [
        f'test_dataloader.dataset.data_root={world}/',
        f'test_dataloader.dataset.ann_file={VAL_INFOS}',
        f'test_evaluator.save_dir={pred_dir}',
    ]
    run_cli(
        [PYTHON, f'{REPO_ROOT}/tools/test.py', SMOKE_S2, str(ckpt), '--device', 'cpu']
        + ['--work-dir', str(tmp_path / 'work'), '--cfg-options', *options]
    )
    online = LaGSInferencer(SMOKE_S2, weights=str(ckpt), device='cpu', cfg_options=dict(SEEDED), seed=123)
    frames = val_frames(world)
    assert len({f['scene'] for f in frames}) == 2
    for frame in frames:
        got = online.step(frame)
        sem, inst = load_prediction(prediction_path(pred_dir, got['scene'], got['token']), layout='ours')
        np.testing.assert_array_equal(got['pano_sem'], sem)
        np.testing.assert_array_equal(got['pano_inst'], inst)
    assert int(got['pano_inst'].max()) > 0  # instances were tracked, not an empty volume
