"""SGE (the authors' streaming successor): per-block parameter counts, checkpoint conversion and the
LaGS <-> SGE refusals, for every released SGE manifest.

For every manifest, the matching config (``configs/sge/``) builds the same parameter count per block
and in total (``tools/analysis/count_params.py --official``), and a checkpoint synthesised from the
manifest converts and loads strictly, with every official value landing in exactly one of our tensors
(each entry is filled with its own index, so a lost, duplicated or misplaced tensor shows up as a
wrong count of that index).
"""

from __future__ import annotations

import math
import os.path as osp
from collections import Counter

import pytest
import torch
from mmengine.config import Config

from lags.release import ReleasedKeyError
from lags.release.checkpoint import (
    BLOCKS,
    SGE_BLOCKS,
    SGE_MARKER,
    check_family,
    check_fits_model,
    convert_released_state,
    detect_variant,
)
from tests.apis.world import tool
from tests.conftest import REPO_ROOT
from tests.parity.official import SGE_EXPERIMENTS, load_manifest, load_sge_manifest
from tests.parity.test_official_checkpoint import CONFIGS as LAGS_CONFIGS
from tests.parity.test_official_checkpoint import _count_params_tool, _lightning

#: The smallest SGE release (R50 f1p7) and the LaGS release it is built on.
SMALLEST = 'sge-r50-nusc-f1p7'
LAGS_SMALLEST = 'lags_2s-r50-nusc-f1'


def _config(name: str) -> str:
    bb, ds, st = SGE_EXPERIMENTS[name]
    return osp.join(REPO_ROOT, 'configs', 'sge', f'sge_{bb}_8xb1-12e_occ3d-{ds}-panoptic-{st}.py')


def _meta_model(config: str):
    return _count_params_tool().build_for_counting(Config.fromfile(config))


def indexed_state(manifest: dict) -> dict[str, torch.Tensor]:
    """Entry i of the manifest filled with the value i (float entries float64, integers int64);
    zero-stride views, so nothing of the full size is allocated."""
    state = {}
    for i, entry in enumerate(manifest['entries']):
        dtype = torch.int64 if entry['dtype'].startswith('int') else torch.float64
        state[entry['name']] = torch.full((), i, dtype=dtype).expand(entry['shape'])
    return state


def _value_counts(state: dict[str, torch.Tensor]) -> Counter:
    """{value: number of elements} over all tensors of ``state`` (each tensor must be constant)."""
    counts: Counter = Counter()
    for key, value in state.items():
        if value.numel() == 0:
            continue
        lo, hi = value.min(), value.max()
        assert lo == hi, f'{key} mixes official entries ({float(lo)} .. {float(hi)})'
        counts[int(lo)] += value.numel()
    return counts


def test_every_sge_release_has_a_config():
    for name in SGE_EXPERIMENTS:
        assert osp.isfile(_config(name)), name


@pytest.mark.parametrize('name', sorted(SGE_EXPERIMENTS))
def test_block_and_total_parameter_counts_equal_the_sge_manifest(name):
    manifest = load_sge_manifest(name)
    rows = _count_params_tool().compare_with_manifest(Config.fromfile(_config(name)), manifest)
    bad = [r for r in rows if r['theirs'] is not None and r['theirs'] != r['ours']]
    assert not bad, bad
    assert any(r['official'] == 'ego_motion_compensation' and r['ours'] == 190_017 for r in rows), rows
    total = rows[-1]
    assert total['official'] == 'total' and total['ours'] == manifest['total_params']


@pytest.mark.parametrize('name', sorted(SGE_EXPERIMENTS))
def test_a_synthesised_sge_checkpoint_converts_and_loads_strictly(name):
    manifest = load_sge_manifest(name)
    state = indexed_state(manifest)
    variant = detect_variant(state)
    assert variant.family == 'sge' and variant.name == name
    converted = convert_released_state(state)
    # every official entry lands whole and once (packed q/k/v splits keep their index)
    expected = Counter({i: math.prod(e['shape']) for i, e in enumerate(manifest['entries'])})
    assert _value_counts(converted) == +expected
    # the 0-d gate stays 0-d, in the encoder's ego-motion compensation; no coarse Gaussian head
    gate = converted['encoder.ego_motion.update_gate']
    assert gate.dim() == 0 and float(gate) == [e['name'] for e in manifest['entries']].index(SGE_MARKER)
    assert not [k for k in converted if k.startswith('encoder.heads.1.')]
    model = _meta_model(_config(name))
    check_fits_model(converted, model)
    model.load_state_dict(converted, strict=True, assign=True)
    assert model.encoder.ego_motion.update_gate.dim() == 0


@pytest.mark.parametrize('name', sorted(LAGS_CONFIGS))
def test_lags_manifests_are_still_detected_as_lags(name):
    state = indexed_state(load_manifest(name))
    variant = detect_variant(state)
    assert variant.family == 'lags' and variant.name == name


def test_the_sge_block_table_references_its_adapters():
    from lags.release import adapters

    assert all(callable(b.convert) and b.convert.__module__ == adapters.__name__ for b in SGE_BLOCKS)
    prefixes = [p for b in SGE_BLOCKS for p in b.released]
    assert len(prefixes) == len(set(prefixes)), prefixes
    # SGE = LaGS's blocks (its encoder decoding the fine stream only) + the ego-motion compensation
    assert [b.ours for b in SGE_BLOCKS] == [b.ours for b in BLOCKS] + ['encoder.ego_motion.']


# ------------------------------------------------------------------ LaGS <-> SGE refusals
def test_a_lags_checkpoint_is_refused_for_an_sge_config_and_vice_versa():
    lags = detect_variant(indexed_state(load_manifest(LAGS_SMALLEST)))
    sge = detect_variant(indexed_state(load_sge_manifest(SMALLEST)))
    sge_model = _meta_model(_config(SMALLEST))
    lags_model = _meta_model(osp.join(REPO_ROOT, 'configs', 'lags', LAGS_CONFIGS[LAGS_SMALLEST]))
    with pytest.raises(
        ReleasedKeyError,
        match=r'is a LaGS release \(lags_2s-r50-nusc-f1\) but sge.py builds an SGE model .*configs/lags',
    ):
        check_family(lags, sge_model, 'sge.py')
    with pytest.raises(
        ReleasedKeyError,
        match=r'is an SGE release \(sge-r50-nusc-f1p7\) but lags.py builds a LaGS model .*configs/sge',
    ):
        check_family(sge, lags_model, 'lags.py')
    check_family(sge, sge_model, 'sge.py')
    check_family(lags, lags_model, 'lags.py')


def test_a_forced_variant_must_agree_with_the_keys():
    sge_state = indexed_state(load_sge_manifest(SMALLEST))
    lags_state = indexed_state(load_manifest(LAGS_SMALLEST))
    with pytest.raises(ReleasedKeyError, match='given as a LaGS checkpoint.*update_gate.*an SGE checkpoint'):
        convert_released_state(sge_state, family='lags')
    with pytest.raises(
        ReleasedKeyError, match='given as an SGE checkpoint.*coarse Gaussian decoders.*a LaGS checkpoint'
    ):
        convert_released_state(lags_state, family='sge')
    both = dict(lags_state, **{SGE_MARKER: torch.zeros(())})
    with pytest.raises(ReleasedKeyError, match='neither release'):
        detect_variant(both)


def test_the_identity_emc_layout_is_sge_without_the_compensation():
    """An SGE checkpoint without ``ego_motion_compensation.*`` (the identity-EMC ablation) is still
    SGE (fine-only Gaussian decoders) and converts without ``encoder.ego_motion``."""
    state = {
        k: v
        for k, v in indexed_state(load_sge_manifest(SMALLEST)).items()
        if not k.startswith('ego_motion_compensation.')
    }
    assert detect_variant(state).family == 'sge'
    converted = convert_released_state(state)
    assert not [k for k in converted if k.startswith('encoder.ego_motion.')]


def test_the_tool_refuses_a_forced_variant_that_contradicts_the_keys(tmp_path):
    manifest = load_sge_manifest(SMALLEST)
    small = {e['name']: torch.zeros(e['shape']) for e in manifest['entries'] if math.prod(e['shape']) < 4096}
    small.update({k: torch.zeros(1) for k in ('img_backbone.conv1.weight',)})
    small['voxel_predictor.2.weight'] = torch.zeros(18, 64, 1, 1, 1)
    src = tmp_path / 'sge.ckpt'
    torch.save(_lightning(small), src)
    dst = tmp_path / 'out.pth'
    with pytest.raises(SystemExit, match='given as a LaGS checkpoint'):
        tool('convert_official_checkpoint').main([str(src), str(dst), '--variant', 'lags'])
    assert not osp.exists(dst)


def test_the_tool_converts_an_sge_release_and_refuses_it_for_a_lags_config(tmp_path):
    state = indexed_state(load_sge_manifest(SMALLEST))
    src = tmp_path / f'{SMALLEST}.ckpt'
    torch.save(_lightning(state), src)  # zero-stride tensors: a small file
    out = tmp_path / 'converted.pth'
    convert = tool('convert_official_checkpoint')
    meta = convert.main([str(src), str(out), '--config', _config(SMALLEST)])
    assert meta['variant'] == SMALLEST and 'SGE' in meta['licence']
    dst = tmp_path / 'refused.pth'
    lags_config = osp.join(REPO_ROOT, 'configs', 'lags', LAGS_CONFIGS[LAGS_SMALLEST])
    with pytest.raises(SystemExit, match='is an SGE release .* builds a LaGS model'):
        convert.main([str(src), str(dst), '--config', lags_config])
    assert not osp.exists(dst)
