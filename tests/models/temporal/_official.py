"""The official SGE state-dict manifests for the temporal-module tests.

Folder ``$LAGS_SGE_MANIFESTS`` (default ``../shared/reference/official-sge`` beside the repository);
tests that need a manifest skip where it is absent.
"""

from __future__ import annotations

import json
import os
import os.path as osp

import pytest

from tests.conftest import REPO_ROOT

SGE_MANIFEST_DIR = os.environ.get(
    'LAGS_SGE_MANIFESTS', osp.join(osp.dirname(REPO_ROOT), 'shared', 'reference', 'official-sge')
)
#: The released SGE model the module tests compare with (every SGE manifest has the same EMC).
SGE_EXPERIMENT = 'sge-v99-nusc-f3p5'


def load_sge_manifest(name: str = SGE_EXPERIMENT) -> dict:
    """One SGE manifest's JSON (skips the test where it is absent)."""
    path = osp.join(SGE_MANIFEST_DIR, f'manifest_{name}.json')
    if not osp.isfile(path):
        pytest.skip(f'official SGE manifest {path} is absent (set LAGS_SGE_MANIFESTS)')
    with open(path) as f:
        return json.load(f)


def entries_under(manifest: dict, prefix: str) -> list[tuple[str, tuple[int, ...]]]:
    """(name without ``prefix``, shape) of the state_dict entries under ``prefix``, in order."""
    return [
        (e['name'][len(prefix) :], tuple(e['shape']))
        for e in manifest['entries']
        if e['name'].startswith(prefix)
    ]


def non_persistent(manifest: dict, name: str) -> dict:
    """The manifest's record of one non-persistent buffer (fails if it is not listed)."""
    found = [b for b in manifest['non_persistent_buffers_not_in_checkpoint'] if b['name'] == name]
    assert found, f'{name} is not among the manifest non-persistent buffers'
    return found[0]
