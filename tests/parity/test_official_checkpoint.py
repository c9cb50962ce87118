"""The whole released model: per-block parameter counts, checkpoint conversion and its refusals.

For every released checkpoint's manifest, the matching paper config builds the same parameter count
per block and in total (``tools/analysis/count_params.py --official``), and a checkpoint synthesised
from the manifest (the Lightning layout, random values of the listed shapes) converts and loads
strictly, with every official value landing in exactly one of our tensors.
"""

from __future__ import annotations

import math
import os
import os.path as osp

import pytest
import torch
from mmengine.config import Config

from lags.release import ReleasedKeyError
from lags.release.checkpoint import (
    check_fits_model,
    convert_released_state,
    detect_variant,
    read_released_checkpoint,
)
from tests.apis.world import tool
from tests.conftest import REPO_ROOT
from tests.parity.official import EXPERIMENTS, load_manifest


def _count_params_tool():
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        '_lags_tool_count_params', osp.join(REPO_ROOT, 'tools', 'analysis', 'count_params.py')
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


CONFIGS = {
    'lags_2s-v99-nusc-f3': 'lags-2s_v99_8xb1-12e_occ3d-nus-panoptic-stage2.py',
    'lags_2s-r50-nusc-f3': 'lags-2s_r50_8xb1-12e_occ3d-nus-panoptic-stage2.py',
    'lags_2s-v99-nusc-f1': 'lags-2s_v99_8xb1-12e_occ3d-nus-panoptic-stage1.py',
    'lags_2s-r50-nusc-f1': 'lags-2s_r50_8xb1-12e_occ3d-nus-panoptic-stage1.py',
    'lags_2s-v99-waymo-f3': 'lags-2s_v99_8xb1-12e_occ3d-waymo-panoptic-stage2.py',
    'lags_2s-r50-waymo-f3': 'lags-2s_r50_8xb1-12e_occ3d-waymo-panoptic-stage2.py',
    'lags_2s-v99-waymo-f1': 'lags-2s_v99_8xb1-12e_occ3d-waymo-panoptic-stage1.py',
    'lags_2s-r50-waymo-f1': 'lags-2s_r50_8xb1-12e_occ3d-waymo-panoptic-stage1.py',
}
#: The smallest release (R50 stage 1): the end-to-end tool runs use it.
SMALLEST = 'lags_2s-r50-nusc-f1'


def _config(name: str) -> str:
    return osp.join(REPO_ROOT, 'configs', 'lags', CONFIGS[name])


def _meta_model(name: str):
    return _count_params_tool().build_model(Config.fromfile(_config(name)))


def synthesise(manifest: dict, dtype: torch.dtype = torch.float32, seed: int = 0) -> dict[str, torch.Tensor]:
    """A state dict of the manifest's keys and shapes; floating entries random, integers zero."""
    gen = torch.Generator().manual_seed(seed)
    state = {}
    for entry in manifest['entries']:
        if entry['dtype'].startswith('int'):
            state[entry['name']] = torch.zeros(entry['shape'], dtype=torch.int64)
        else:
            state[entry['name']] = torch.randn(entry['shape'], generator=gen, dtype=dtype)
    return state


def test_every_release_has_a_config():
    assert set(CONFIGS) == set(EXPERIMENTS)
    for name in CONFIGS:
        assert osp.isfile(_config(name)), name


@pytest.mark.parametrize('name', sorted(CONFIGS))
def test_block_and_total_parameter_counts_equal_the_manifest(name):
    manifest = load_manifest(name)
    rows = _count_params_tool().compare_with_manifest(Config.fromfile(_config(name)), manifest)
    bad = [r for r in rows if r['theirs'] is not None and r['theirs'] != r['ours']]
    assert not bad, bad
    total = rows[-1]
    assert total['official'] == 'total' and total['ours'] == manifest['total_params']


@pytest.mark.parametrize('name', sorted(CONFIGS))
def test_a_synthesised_checkpoint_converts_and_loads_strictly(name):
    manifest = load_manifest(name)
    state = synthesise(manifest)
    variant = detect_variant(state)
    assert variant.name == name
    converted = convert_released_state(state)
    # every value lands somewhere: element count and sum are preserved
    assert sum(v.numel() for v in converted.values()) == sum(v.numel() for v in state.values())
    total_in = math.fsum(float(v.double().sum()) for v in state.values())
    total_out = math.fsum(float(v.double().sum()) for v in converted.values())
    assert total_out == pytest.approx(total_in, rel=1e-9, abs=1e-6)
    model = _meta_model(name)
    check_fits_model(converted, model)
    model.load_state_dict(converted, strict=True, assign=True)


@pytest.mark.full_size
def test_every_official_value_lands_in_exactly_one_of_ours():
    """Official values numbered 0..N-1 (float64): the converted tensors hold each number once, so
    splits (packed q/k/v), kernel permutations and renames lose and duplicate nothing."""
    manifest = load_manifest(SMALLEST)
    state, start = {}, 0
    for entry in manifest['entries']:
        n = math.prod(entry['shape'])
        state[entry['name']] = torch.arange(start, start + n, dtype=torch.float64).view(entry['shape'])
        start += n
    converted = convert_released_state(state)
    values = torch.cat([v.reshape(-1) for v in converted.values()]).sort().values
    assert torch.equal(values, torch.arange(start, dtype=torch.float64))


def test_packed_qkv_is_split_in_order():
    """A packed in_proj lands either whole (our layer keeps nn.MultiheadAttention's packing) or as
    q, k and v, its row blocks in that order."""
    state = synthesise(load_manifest('lags_2s-v99-nusc-f3'))
    converted = convert_released_state(state)
    packed = [k for k in state if k.endswith('in_proj_weight')]
    assert packed
    split = 0
    for key in packed:
        q, k, v = state[key].chunk(3)
        same_shape = [(n, t) for n, t in converted.items() if t.dtype == q.dtype]
        if any(t.shape == state[key].shape and torch.equal(t, state[key]) for _, t in same_shape):
            continue
        hits = [n for n, t in same_shape if t.shape == q.shape and torch.equal(t, q)]
        assert len(hits) == 1 and hits[0].endswith('q_proj.weight'), (key, hits)
        stem = hits[0][: -len('q_proj.weight')]
        assert torch.equal(converted[stem + 'k_proj.weight'], k), key
        assert torch.equal(converted[stem + 'v_proj.weight'], v), key
        split += 1
    print(f'{split} of {len(packed)} packed projections split')


# ------------------------------------------------------------------ the tool and its refusals
def _lightning(state: dict, **extra) -> dict:
    return {
        'state_dict': state,
        'current_model_state': {k: v.clone() for k, v in state.items()},
        'averaging_state': {'n_averaged': torch.tensor(10)},
        'epoch': 11,
        'global_step': 123,
        'pytorch-lightning_version': '2.6.6',
        **extra,
    }


@pytest.fixture(scope='module')
def released_file(tmp_path_factory) -> str:
    state = synthesise(load_manifest(SMALLEST))
    path = tmp_path_factory.mktemp('release') / f'{SMALLEST}.ckpt'
    torch.save(_lightning(state), path)
    return str(path)


@pytest.mark.full_size
def test_tool_converts_a_release_and_load_from_accepts_it(released_file, tmp_path):
    from lags.engine.checkpoint import checkpoint_fit, checkpoint_state_dict

    out = tmp_path / 'converted.pth'
    convert = tool('convert_official_checkpoint')
    convert.main([released_file, str(out), '--config', _config(SMALLEST)])
    ckpt = torch.load(out, weights_only=False)
    assert ckpt['meta']['variant'] == SMALLEST and ckpt['meta']['source'] == osp.abspath(released_file)
    assert 'EMA' in ckpt['meta']['weights'] and ckpt['meta']['official_epoch'] == 11
    model = _meta_model(SMALLEST)
    state = checkpoint_state_dict(ckpt, str(out))
    fit = checkpoint_fit(model.state_dict(), state)
    assert not fit.missing and not fit.unexpected and not fit.shape_mismatches
    raw_out = tmp_path / 'raw.pth'
    convert.main([released_file, str(raw_out), '--raw'])
    assert 'raw' in torch.load(raw_out, weights_only=False)['meta']['weights']


def _refused(args: list[str], match: str, dst) -> None:
    with pytest.raises(SystemExit, match=match):
        tool('convert_official_checkpoint').main(args)
    assert not osp.exists(dst), 'nothing may be written on refusal'
    assert not [p for p in os.listdir(osp.dirname(dst)) if p.startswith('.convert-')]


def test_refuses_files_that_are_no_lightning_checkpoint(tmp_path):
    dst = tmp_path / 'out.pth'
    bare = tmp_path / 'bare.pt'
    torch.save(torch.zeros(3), bare)
    _refused([str(bare), str(dst)], 'not a Lightning checkpoint', dst)
    no_state = tmp_path / 'no_state.ckpt'
    torch.save({'epoch': 1}, no_state)
    _refused([str(no_state), str(dst)], "no 'state_dict'", dst)
    mmengine_ckpt = tmp_path / 'mmengine.pth'
    torch.save(
        {'state_dict': {'img_backbone.conv1.weight': torch.zeros(1)}, 'meta': {'epoch': 1}}, mmengine_ckpt
    )
    _refused([str(mmengine_ckpt), str(dst)], 'mmengine checkpoint', dst)
    garbage = tmp_path / 'garbage.ckpt'
    garbage.write_bytes(b'not a torch file')
    _refused([str(garbage), str(dst)], 'cannot be read', dst)
    _refused([str(tmp_path / 'absent.ckpt'), str(dst)], 'does not exist', dst)
    no_raw = tmp_path / 'no_raw.ckpt'
    torch.save({'state_dict': {}, 'pytorch-lightning_version': '2.6.6'}, no_raw)
    _refused([str(no_raw), str(dst), '--raw'], 'current_model_state', dst)


def test_refuses_a_waymo_checkpoint_given_a_nuscenes_config(tmp_path):
    waymo = {
        'img_backbone.conv1.weight': torch.zeros(64, 3, 7, 7),
        'voxel_predictor.2.weight': torch.zeros(16, 64, 1, 1, 1),
    }
    src = tmp_path / 'waymo.ckpt'
    torch.save(_lightning(waymo), src)
    dst = tmp_path / 'out.pth'
    _refused([str(src), str(dst), '--config', _config(SMALLEST)], 'waymo model .16 occupancy classes', dst)


@pytest.mark.parametrize('kind', ['missing', 'unexpected', 'shape'])
def test_key_refusals_name_the_keys(kind):
    manifest = load_manifest(SMALLEST)
    state = synthesise(manifest)
    victim = 'depth_net.depth_conv.4.weight'
    if kind == 'missing':
        del state[victim]
        match = 'missing'
    elif kind == 'unexpected':
        state['depth_net.extra_head.weight'] = torch.zeros(3)
        match = 'extra_head'
    else:
        state[victim] = torch.zeros(7, 256, 1, 1)
        match = 'shape mismatch'
    model = _meta_model(SMALLEST)
    with pytest.raises(ReleasedKeyError, match=match) as err:
        check_fits_model(convert_released_state(state), model)
    if kind != 'unexpected':
        assert 'depth_head.' in str(err.value)


def test_reader_takes_the_ema_weights_by_default_and_the_raw_ones_on_request(tmp_path):
    ema = {'voxel_predictor.2.weight': torch.ones(18, 64, 1, 1, 1)}
    ckpt = _lightning(ema)
    ckpt['current_model_state'] = {'voxel_predictor.2.weight': torch.zeros(18, 64, 1, 1, 1)}
    path = tmp_path / 'r.ckpt'
    torch.save(ckpt, path)
    state, extras = read_released_checkpoint(str(path))
    assert float(state['voxel_predictor.2.weight'].sum()) == 18 * 64 and extras['epoch'] == 11
    raw, _ = read_released_checkpoint(str(path), raw=True)
    assert float(raw['voxel_predictor.2.weight'].sum()) == 0


def test_blocks_reference_their_adapters():
    """The block table holds the adapter functions themselves (no names resolved at run time), and no
    released prefix is owned by two blocks."""
    from lags.release import adapters
    from lags.release.checkpoint import BLOCKS

    assert all(callable(b.convert) and b.convert.__module__ == adapters.__name__ for b in BLOCKS)
    prefixes = [p for b in BLOCKS for p in b.released]
    assert len(prefixes) == len(set(prefixes)), prefixes
