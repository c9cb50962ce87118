"""Parity of the GT instance labels (``LaGSBuildInstanceLabels`` / ``assign_instance_ids``) with the
official ``gt_instances`` fixture (the release's ``occupancy.BuildInstanceLabels``).

Conventions bridged here, explicitly:

- layout: the fixture's grids are [Z, Y, X]; ours are (X, Y, Z) (transposed in and out);
- boxes: the fixture's are nuScenes ``[cx, cy, cz]`` (geometric centre), ``[w, l, h]``, ``yaw`` in the
  ego frame; ours are ``[x, y, z, l, w, h, yaw]`` with the length along the heading (``w`` / ``l``
  swapped), and the pipeline's mmdet3d ``LiDARInstance3DBoxes`` are bottom-centred (``z - h / 2``);
- classes: box classes are detection-order indices (``box_class_order``), mapped by name to Occ3D
  ids (``occ3d_classes``), the class space of our box labels and semantics;
- ids: the release's are nuScenes instance-table indices with -1 = none; ours (converter and
  pipeline) are index + 1 with 0 = none. The function takes ``no_instance_id=-1`` and the fixture's
  ids as they are; the transform gets id + 1 and its output is compared minus 1.

Every shape, id, count and config value comes from the sidecar / npz.
"""

from __future__ import annotations

import os.path as osp
import re

import numpy as np
import pytest
import torch
from mmdet3d.registry import TRANSFORMS
from mmdet3d.structures import LiDARInstance3DBoxes
from mmengine.config import Config

import lags  # noqa: F401  (registration)
from lags.datasets.converters.box_assignment import DETAIL_KEYS, assign_instance_ids
from tests.conftest import REPO_ROOT
from tests.parity.official import Fixture

STAGE = 'gt_instances'
DTYPES = (np.float64, np.float32)
PAPER_DATASET = osp.join(REPO_ROOT, 'configs', '_base_', 'datasets', 'occ3d_nuscenes_panoptic.py')
#: float32 bound of ``assign_metric`` (a debug float, atol = atol_scale x its max): the fixture states
#: an rtol for float64 only; float32 rounding of coordinates up to ~100 m gives ~1e-5 (m or m^2).
FP32_METRIC = dict(rtol=1e-6, atol_scale=1e-6)


@pytest.fixture(scope='module')
def fixture() -> Fixture:
    return Fixture(STAGE)


def _metric_rtol(fixture: Fixture) -> float:
    match = re.search(r'assign_metric.*?rtol\s*([0-9.eE+-]+)', fixture.sidecar['tolerances'])
    assert match, f"no assign_metric rtol in the sidecar's tolerances: {fixture.sidecar['tolerances']!r}"
    return float(match.group(1))


def _inputs(fixture: Fixture, dtype) -> dict:
    """Our inputs from the fixture: (X, Y, Z) semantics, (M, 7) boxes [x, y, z, l, w, h, yaw]."""
    cfg, npz = fixture.sidecar['config'], fixture.npz
    occ, det = cfg['occ3d_classes'], cfg['box_class_order']
    sem_zyx = npz['input:semantics']
    assert list(sem_zyx.shape) == list(reversed(cfg['grid_xyz'])), 'semantics are [Z, Y, X]'
    centre, wlh, yaw = npz['input:box_center'], npz['input:box_wlh'], npz['input:box_yaw']
    boxes = np.concatenate([centre, wlh[:, [1, 0, 2]], yaw[:, None]], axis=1).astype(dtype)
    labels = np.array([occ.index(det[int(k)]) for k in npz['input:box_class_det']], dtype=np.int64)
    things = [occ.index(name) for name in cfg['instance_classes']]
    size = npz['input:voxel_size']
    offset = npz['input:voxel_offset']
    return dict(
        semantics=sem_zyx.transpose(2, 1, 0),
        boxes=boxes,
        labels=labels,
        ids=npz['input:box_instance_id'].astype(np.int64),
        things=things,
        voxel_size=size,
        grid_min=offset,
        occ_range=np.concatenate([offset, offset + size * np.asarray(cfg['grid_xyz'])]),
        max_distance=float(cfg['max_distance']),
    )


def _paper_step() -> dict:
    cfg = Config.fromfile(PAPER_DATASET)
    steps = [s for s in cfg.test_pipeline if s['type'] == 'LaGSBuildInstanceLabels']
    assert len(steps) == 1, 'the paper nuScenes test pipeline builds the instance labels once'
    for name in ('train_pipeline', 'clip_train_pipeline'):
        types = [s['type'] for s in cfg[name]]
        assert types.index('LaGSBuildInstanceLabels') == types.index('LaGSGridFrame') + 1, name
        assert types.index('LaGSBuildInstanceLabels') < types.index('LaGSDropInstancesWithoutOccupancy')
    return dict(steps[0])


def test_paper_config_uses_the_release_values(fixture):
    step = _paper_step()
    inp = _inputs(fixture, np.float64)
    assert step['max_distance'] == inp['max_distance']
    assert sorted(step['thing_classes']) == sorted(inp['things'])


@pytest.mark.parametrize('dtype', DTYPES, ids=lambda d: d.__name__)
def test_function_matches_every_output(fixture, dtype):
    inp = _inputs(fixture, dtype)
    out = assign_instance_ids(
        inp['semantics'],
        inp['boxes'],
        inp['labels'],
        inp['ids'],
        inp['things'],
        inp['grid_min'],
        inp['voxel_size'],
        max_distance=inp['max_distance'],
        no_instance_id=-1,
        return_details=True,
    )
    assert set(fixture.outputs()) == set(DETAIL_KEYS)
    tol = dict(rtol=_metric_rtol(fixture), atol_scale=0.0) if dtype == np.float64 else FP32_METRIC
    metric_atol = tol['atol_scale'] * float(np.abs(fixture.npz['output:assign_metric']).max())
    for key in DETAIL_KEYS:
        ours = torch.from_numpy(np.ascontiguousarray(out[key].transpose(2, 1, 0)))
        if key == 'assign_metric':
            fixture.check(key, ours, **tol)
            continue
        ref = torch.from_numpy(fixture.npz[f'output:{key}'].astype(np.int64))
        assert ours.shape == ref.shape, key
        bad = ours != ref
        assert not bool(bad.any()), (
            f'{key}: {int(bad.sum())} voxels differ, first [z, y, x] {bad.nonzero()[:5].tolist()}'
        )
    # the sidecar's summary counts and probes
    counts = fixture.sidecar['counts']
    reason = out['assign_reason']
    for code, n in counts['by_reason'].items():
        assert int((reason == int(code)).sum()) == n, f'reason {code}'
    assert int((reason != 0).sum()) == counts['thing_voxels']
    assert int((out['multi_overlap_tied_boxes'] > 1).sum()) == counts['multi_overlap_exact_ties']
    for name, probe in fixture.sidecar['probes'].items():
        z, y, x = probe['zyx']
        at = {k: out[k][x, y, z] for k in DETAIL_KEYS}
        assert inp['semantics'][x, y, z] == probe['semantic'], name
        assert at['instance_ids'] == probe['instance_id'], name
        assert at['assign_reason'] == probe['reason'], name
        assert at['overlap_count'] == probe['overlap_count'], name
        assert at['assigned_box_index'] == probe['box_index'], name
        assert at['multi_overlap_tied_boxes'] == probe['tied_boxes'], name
        if probe['metric'] is not None:
            expected = pytest.approx(probe['metric'], rel=tol['rtol'], abs=metric_atol)
            assert at['assign_metric'] == expected, name


@pytest.mark.parametrize('dtype', DTYPES, ids=lambda d: d.__name__)
def test_registered_transform_as_the_paper_config_uses_it(fixture, dtype):
    """The paper nuScenes pipeline's step in the grid frame: float32 on the pipeline's mmdet3d boxes
    (bottom-centred; the structure holds float32), float64 on a plain gravity-centred (M, 7) array."""
    inp = _inputs(fixture, dtype)
    if dtype == np.float32:
        bottom = inp['boxes'].copy()
        bottom[:, 2] -= bottom[:, 5] / 2  # gravity centre -> mmdet3d's bottom centre
        boxes = LiDARInstance3DBoxes(torch.from_numpy(bottom), box_dim=7)
        np.testing.assert_allclose(boxes.gravity_center.numpy(), inp['boxes'][:, :3], atol=1e-6)
    else:
        boxes = inp['boxes']
    step = dict(_paper_step(), occ_range=inp['occ_range'].tolist(), voxel_size=inp['voxel_size'].tolist())
    transform = TRANSFORMS.build(step)
    results = dict(
        gt_pano_sem=inp['semantics'].copy(),
        gt_pano_inst=np.zeros(inp['semantics'].shape, dtype=np.int64),  # what a label file held
        grid_frame='ego',
        gt_bboxes_3d=boxes,
        gt_labels_3d=inp['labels'],
        gt_instance_ids=inp['ids'] + 1,  # ours: nuScenes index + 1, 0 = none
    )
    out = transform(results)['gt_pano_inst']
    assert out.dtype == np.int64 and out.shape == inp['semantics'].shape
    ref = fixture.npz['output:instance_ids']
    ours = out.transpose(2, 1, 0) - 1  # back to [Z, Y, X], -1 = none
    bad = ours != ref
    assert not bad.any(), f'{int(bad.sum())} voxels differ, first [z, y, x] {np.argwhere(bad)[:5].tolist()}'
