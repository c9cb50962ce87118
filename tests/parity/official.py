"""Helpers of the parity tests: the released model's manifests, the per-stage forward fixtures and
the fixtures' deterministic weight rule.

The fixture folder is ``$LAGS_PARITY_FIXTURES`` (default ``../shared/reference/official-lags/fixtures``
beside the repository) and the manifests ``$LAGS_OFFICIAL_MANIFESTS`` (default its parent); tests that
need them skip where they are absent. Seeds and shapes come from each fixture's JSON sidecar, so the
tests run unchanged on any fixture set of that format.
"""

from __future__ import annotations

import json
import os
import os.path as osp
import zlib
from collections.abc import Iterable, Mapping

import numpy as np
import pytest
import torch

from tests.conftest import REPO_ROOT

_DEFAULT_REFERENCE = osp.join(osp.dirname(REPO_ROOT), 'shared', 'reference', 'official-lags')
FIXTURE_DIR = os.environ.get('LAGS_PARITY_FIXTURES', osp.join(_DEFAULT_REFERENCE, 'fixtures'))
MANIFEST_DIR = os.environ.get('LAGS_OFFICIAL_MANIFESTS', osp.dirname(osp.abspath(FIXTURE_DIR)))
#: The released experiments: manifest name -> (backbone, dataset, stage).
EXPERIMENTS = {
    'lags_2s-v99-nusc-f3': ('v99', 'nus', 'stage2'),
    'lags_2s-r50-nusc-f3': ('r50', 'nus', 'stage2'),
    'lags_2s-v99-nusc-f1': ('v99', 'nus', 'stage1'),
    'lags_2s-r50-nusc-f1': ('r50', 'nus', 'stage1'),
    'lags_2s-v99-waymo-f3': ('v99', 'waymo', 'stage2'),
    'lags_2s-r50-waymo-f3': ('r50', 'waymo', 'stage2'),
    'lags_2s-v99-waymo-f1': ('v99', 'waymo', 'stage1'),
    'lags_2s-r50-waymo-f1': ('r50', 'waymo', 'stage1'),
}
#: The experiment the fixtures were made with (FIXTURES.md).
FIXTURE_EXPERIMENT = 'lags_2s-v99-nusc-f3'


def manifest_path(name: str) -> str:
    return osp.join(MANIFEST_DIR, f'manifest_{name}.json')


def load_manifest(name: str = FIXTURE_EXPERIMENT) -> dict:
    """The manifest JSON of one released checkpoint (skips the test where it is absent)."""
    path = manifest_path(name)
    if not osp.isfile(path):
        pytest.skip(f'official manifest {path} is absent (set LAGS_OFFICIAL_MANIFESTS)')
    with open(path) as f:
        return json.load(f)


class Fixture:
    """One stage's fixture: ``npz`` arrays and the JSON ``sidecar``."""

    def __init__(self, stage: str) -> None:
        base = osp.join(FIXTURE_DIR, stage)
        if not osp.isfile(base + '.npz') or not osp.isfile(base + '.json'):
            pytest.skip(f'parity fixture {base}.npz/.json is absent (set LAGS_PARITY_FIXTURES)')
        with open(base + '.json') as f:
            self.sidecar = json.load(f)
        self.npz = dict(np.load(base + '.npz'))
        self.stage = stage

    @property
    def seed(self) -> str:
        return str(self.sidecar['weight_seed'])

    @property
    def prefixes(self) -> list[str]:
        prefix = self.sidecar['state_dict_prefix']
        return [prefix] if isinstance(prefix, str) else list(prefix)

    def input(self, name: str, dtype: torch.dtype = torch.float64) -> torch.Tensor:
        """``input:<name>`` cast up (float16-stored inputs are exact) to ``dtype`` (bool stays bool)."""
        value = self.npz[f'input:{name}']
        tensor = torch.from_numpy(np.asarray(value))
        return tensor if tensor.dtype == torch.bool else tensor.to(dtype)

    def outputs(self) -> list[str]:
        return sorted(k[len('output:') : -len(':shape')] for k in self.npz if k.endswith(':shape'))

    def check(self, name: str, ours: torch.Tensor, *, rtol: float, atol_scale: float) -> None:
        """Compares ``ours`` with ``output:<name>``: the whole array, or where the fixture keeps a subset,
        its values at the stored flat indices plus the total and absolute sums.

        ``atol = atol_scale * max|ref|`` (FIXTURES.md: tolerances scale with the output's magnitude).
        """
        shape = tuple(int(v) for v in self.npz[f'output:{name}:shape'])
        ours = ours.detach().to(torch.float64).cpu()
        assert tuple(ours.shape) == shape, (
            f'{self.stage}:{name}: shape {tuple(ours.shape)} != fixture {shape}'
        )
        if f'output:{name}' in self.npz:
            ref = torch.from_numpy(np.asarray(self.npz[f'output:{name}'])).to(torch.float64)
            if ref.dtype == torch.bool:
                assert torch.equal(ours.bool(), ref), f'{self.stage}:{name}: boolean output differs'
                return
            _close(f'{self.stage}:{name}', ours, ref, rtol, atol_scale)
            return
        idx = torch.from_numpy(self.npz[f'output:{name}:subset_idx'].astype(np.int64))
        ref = torch.from_numpy(self.npz[f'output:{name}:subset_val']).to(torch.float64)
        _close(f'{self.stage}:{name} (subset)', ours.flatten()[idx], ref, rtol, atol_scale)
        total = torch.tensor(float(self.npz[f'output:{name}:total_sum']), dtype=torch.float64)
        abs_sum = torch.tensor(float(self.npz[f'output:{name}:abs_sum']), dtype=torch.float64)
        scale = max(float(abs_sum), 1e-12)
        assert abs(float(ours.abs().sum()) - float(abs_sum)) <= max(rtol, atol_scale) * scale * 10, (
            f'{self.stage}:{name}: abs sum {float(ours.abs().sum())} != fixture {float(abs_sum)}'
        )
        assert abs(float(ours.sum()) - float(total)) <= max(rtol, atol_scale) * scale * 10, (
            f'{self.stage}:{name}: sum {float(ours.sum())} != fixture {float(total)}'
        )


def _close(label: str, ours: torch.Tensor, ref: torch.Tensor, rtol: float, atol_scale: float) -> None:
    atol = atol_scale * float(ref.abs().max().clamp_min(1e-12))
    err = (ours - ref).abs()
    bound = atol + rtol * ref.abs()
    bad = err > bound
    assert not bool(bad.any()), (
        f'{label}: {int(bad.sum())}/{bad.numel()} values off; max |diff| {float(err.max()):.3e} '
        f'(atol {atol:.3e}, rtol {rtol:g}, max |ref| {float(ref.abs().max()):.3e})'
    )


def rule_tensor(seed: str, key: str, shape: Iterable[int], dtype: str = 'float32') -> torch.Tensor:
    """The fixtures' weight of one official state-dict entry (FIXTURES.md, "Weight rule")."""
    shape = tuple(int(v) for v in shape)
    if dtype.startswith('int') or key.endswith('num_batches_tracked'):
        return torch.zeros(shape, dtype=torch.int64)
    rng = np.random.default_rng(zlib.crc32(f'{seed}:{key}'.encode()))
    scale = np.float32(0.05 if len(shape) >= 2 else 0.1)
    w = rng.standard_normal(shape).astype(np.float32) * scale
    if key.endswith('running_var'):
        value = 1 + np.abs(w)
    elif key.endswith('.weight') and len(shape) == 1:
        value = 1 + w
    else:
        value = w
    return torch.from_numpy(np.asarray(value, dtype=np.float32))


def official_state(
    prefixes: Iterable[str], *, seed: str, manifest: Mapping | None = None, strip: bool = True
) -> dict[str, torch.Tensor]:
    """The rule's weights of every manifest entry under ``prefixes`` (keys with the prefix removed when
    ``strip``; one prefix only then)."""
    prefixes = list(prefixes)
    manifest = load_manifest() if manifest is None else manifest
    if strip and len(prefixes) != 1:
        raise ValueError('strip=True needs exactly one prefix')
    out = {}
    for entry in manifest['entries']:
        name = entry['name']
        for prefix in prefixes:
            if name.startswith(prefix):
                key = name[len(prefix) :] if strip else name
                out[key] = rule_tensor(seed, name, entry['shape'], entry['dtype'])
                break
    if not out:
        raise AssertionError(f'no manifest entry under {prefixes}')
    return out


def block_param_count(manifest: Mapping, prefix: str) -> int:
    """Parameters (not buffers) of the manifest under ``prefix``."""
    return sum(
        int(np.prod(e['shape']))
        for e in manifest['entries']
        if e['kind'] == 'param' and e['name'].startswith(prefix)
    )


# ------------------------------------------------------------------ SGE (the streaming successor)
#: The SGE manifests' folder: ``$SGE_OFFICIAL_MANIFESTS`` (default ``../shared/reference/official-sge``
#: beside the repository); tests that need them skip where they are absent.
SGE_MANIFEST_DIR = os.environ.get(
    'SGE_OFFICIAL_MANIFESTS', osp.join(osp.dirname(_DEFAULT_REFERENCE), 'official-sge')
)
#: The released SGE experiments: manifest name -> (backbone, dataset, stage).
SGE_EXPERIMENTS = {
    f'sge-{bb}-{ds}-{st}': (bb, {'nusc': 'nus'}.get(ds, ds), st)
    for bb in ('v99', 'r50')
    for ds in ('nusc', 'waymo')
    for st in ('f1p7', 'f3p5')
}


def load_sge_manifest(name: str) -> dict:
    """The manifest JSON of one released SGE checkpoint (skips the test where it is absent)."""
    path = osp.join(SGE_MANIFEST_DIR, f'manifest_{name}.json')
    if not osp.isfile(path):
        pytest.skip(f'official SGE manifest {path} is absent (set SGE_OFFICIAL_MANIFESTS)')
    with open(path) as f:
        return json.load(f)
