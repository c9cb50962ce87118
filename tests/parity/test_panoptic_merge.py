"""Parity of the inference merge with the release's ``PanopticMaskPredictor`` (``panoptic_merge``
fixture), in float64 and float32: our registered ``LaGSPanopticFusionHead`` as the nuScenes paper
config builds it (classes, thresholds, merge mode from the config), fed the fixture's logits.

Instance ids: the fixture holds the release's (-1 = none, track 0 valid); ours are the release's + 1
(``prediction_io.from_official_ids``), and our output is compared after ``to_official_ids``, the
mapping the official prediction files are written with.
"""

from __future__ import annotations

import os.path as osp

import numpy as np
import pytest
import torch
from mmdet3d.registry import MODELS
from mmengine.config import Config

from lags.datasets.occ3d_classes import OCC3D_NUSCENES_CLASSES
from lags.evaluation.functional.prediction_io import from_official_ids, to_official_ids
from lags.models.decoders import merge_panoptic
from lags.models.utils.shared_config import inject_shared
from lags.structures import PanopticClasses
from tests.conftest import REPO_ROOT
from tests.parity.official import Fixture

STAGE = 'panoptic_merge'
#: The nuScenes paper config of the fixture's experiment (lags/nuscenes-v99-2s-f3).
CONFIG = osp.join(REPO_ROOT, 'configs', 'lags', 'lags-2s_v99_8xb1-12e_occ3d-nus-panoptic-stage2.py')
#: Score tolerances of the fixture docs; merged_overlap is a float32 division in the release.
SCORE_RTOL = {torch.float64: 1e-12, torch.float32: 1e-6}
OVERLAP_RTOL = 1e-6


@pytest.fixture(scope='module')
def fx() -> Fixture:
    return Fixture(STAGE)


@pytest.fixture(scope='module')
def model_cfg():
    return Config.fromfile(CONFIG).model


def _paper_head(model_cfg):
    """The fusion head as ``LaGS.__init__`` builds it: classes from the decoder config."""
    dec = model_cfg.decoder
    classes = PanopticClasses.of(dec.thing_classes, dec.stuff_classes, dec.free_label, dec.semantic_classes)
    return MODELS.build(
        inject_shared(
            model_cfg.panoptic_fusion_head,
            'LaGSPanopticFusionHead',
            thing_classes=classes.thing,
            stuff_classes=classes.stuff,
            free_label=classes.free,
            semantic_classes=classes.semantic,
        )
    )


def _label_map(source: list[str], target: list[str]) -> list[int]:
    """The release's ``build_label_map``: each source name's index in ``target`` (-1 if absent)."""
    return [target.index(n) if n in target else -1 for n in source]


def test_paper_config_has_the_releases_classes_and_thresholds(fx, model_cfg):
    cfg = fx.sidecar['config']
    head = _paper_head(model_cfg)
    target = list(cfg['target_labels'])
    # our Occ3D-nuScenes class ids are the release's target (occupancy) ids
    assert list(OCC3D_NUSCENES_CLASSES) == target
    inst_map = _label_map(cfg['instance_labels_logit_order'], target)
    sem_map = _label_map(cfg['semantic_labels_logit_order'], target)
    assert list(head.classes.thing) == inst_map
    assert list(head.classes.thing) == fx.npz['output:instance_logit_to_occ3d_class'].tolist()
    assert list(head.classes.semantic) == sem_map
    assert sorted(head.classes.thing) == sorted(target.index(n) for n in cfg['thing'])
    assert sorted(head.classes.stuff) == sorted(target.index(n) for n in cfg['stuff'])
    assert head.classes.free == target.index(cfg['free'][0]) == cfg['default_class']
    assert head.merge_mode == 'joint'
    assert head.score_thr == cfg['instance_class_score_threshold']
    assert head.sem_score_thr == cfg['semantic_class_score_threshold']
    assert head.mask_thr == head.stuff_mask_thr == cfg['occupancy_score_threshold']
    assert head.overlap_thr == cfg['overlap_threshold']
    assert cfg['exclude_free'] is True  # ours always drops free semantic queries
    assert cfg['default_instance_id'] == -1  # the release's files; ours is 0 (see the module docstring)


def _exact(name: str, ours: torch.Tensor, fx: Fixture) -> None:
    ref = torch.from_numpy(np.asarray(fx.npz[f'output:{name}']))
    shape = tuple(int(v) for v in fx.npz[f'output:{name}:shape'])
    assert tuple(ours.shape) == shape, f'{name}: shape {tuple(ours.shape)} != {shape}'
    if ref.dtype == torch.bool:
        assert torch.equal(ours.cpu().bool(), ref), f'{name} differs at {(ours.cpu() != ref).nonzero()[:5]}'
    else:
        ours = ours.cpu().long()
        bad = ours != ref.long()
        assert not bool(bad.any()), (
            f'{name}: {int(bad.sum())} values differ, first at {bad.nonzero()[:5].tolist()}: '
            f'ours {ours[bad][:5].tolist()} vs fixture {ref.long()[bad][:5].tolist()}'
        )


def _inputs(fx: Fixture, dtype: torch.dtype) -> dict:
    return dict(
        inst_cls_logits=fx.input('instance_class_logits', dtype),
        inst_mask_logits=fx.input('instance_mask_logits', dtype),  # [Q, Z, Y, X]
        sem_cls_logits=fx.input('semantic_class_logits', dtype),
        sem_mask_logits=fx.input('semantic_mask_logits', dtype),
        inst_valid=fx.input('instance_valid'),
    )


@pytest.mark.parametrize('dtype', [torch.float64, torch.float32], ids=['float64', 'float32'])
def test_panoptic_merge_parity(fx, model_cfg, dtype):
    head = _paper_head(model_cfg)
    inputs = _inputs(fx, dtype)
    release_ids = fx.npz['input:instance_ids'].astype(np.int64)
    assert (release_ids >= 0).all()
    ours_ids = torch.from_numpy(from_official_ids(release_ids))
    out = head.merge_logits(**inputs, inst_ids=ours_ids, return_details=True)
    det, sel = out['details'], out['details']['selection']
    checked = set()

    def exact(name, ours):
        _exact(name, ours, fx)
        checked.add(name)

    def close(name, ours, rtol):
        assert ours.dtype == dtype or name == 'merged_overlap', (name, ours.dtype)
        fx.check(name, ours, rtol=rtol, atol_scale=0.0)
        checked.add(name)

    exact('instance_logit_to_occ3d_class', torch.tensor(head.classes.thing))
    exact('semantics', out['pano_sem'])
    exact('instance_ids', torch.from_numpy(to_official_ids(out['pano_inst'].numpy())))
    exact('instance_label_occ3d', sel.inst_labels)
    exact('instance_keep', sel.inst_keep)
    exact('semantic_label_occ3d', sel.sem_labels)
    exact('semantic_keep', sel.sem_keep)
    close('instance_score', sel.inst_scores, SCORE_RTOL[dtype])
    close('semantic_score', sel.sem_scores, SCORE_RTOL[dtype])
    exact('dominant_index', det['dominant_index'])
    exact('merged_source_query', det['source_query'])
    exact('merged_n_painted', det['n_painted'])
    exact('merged_included', det['included'])
    assert det['overlap'].dtype == torch.float32
    close('merged_overlap', det['overlap'], OVERLAP_RTOL)
    assert checked == set(fx.outputs()), (
        f'fixture outputs not compared: {sorted(set(fx.outputs()) - checked)}'
    )
    # The probes of the sidecar (each a designed case), read from our outputs.
    official_inst = to_official_ids(out['pano_inst'].numpy())
    for name, probe in fx.sidecar['probes'].items():
        z, y, x = probe['zyx']
        assert int(out['pano_sem'][z, y, x]) == probe['semantics'], name
        assert int(official_inst[z, y, x]) == probe['instance_id'], name
        assert int(det['dominant_index'][z, y, x]) == probe['dominant_merged_index'], name
    # Voxel chunking (the head's memory bound) changes nothing, the overlap counts included.
    head.chunk_voxels = 7
    chunked = head.merge_logits(**inputs, inst_ids=ours_ids, return_details=True)
    assert torch.equal(chunked['pano_sem'], out['pano_sem'])
    assert torch.equal(chunked['pano_inst'], out['pano_inst'])
    assert torch.equal(chunked['details']['n_painted'], det['n_painted'])


@pytest.mark.parametrize('dtype', [torch.float64, torch.float32], ids=['float64', 'float32'])
def test_functional_merge_in_the_releases_id_convention(fx, model_cfg, dtype):
    """``merge_panoptic`` with ``no_instance_id=-1`` takes the release's ids (track 0) as they are."""
    head = _paper_head(model_cfg)
    inputs = _inputs(fx, dtype)
    sem, inst = merge_panoptic(
        inputs['inst_cls_logits'].sigmoid(),
        inputs['inst_mask_logits'].sigmoid(),
        inputs['sem_cls_logits'].sigmoid(),
        inputs['sem_mask_logits'].sigmoid(),
        head.classes.thing,
        head.classes.semantic,
        head.classes.free,
        score_thr=head.score_thr,
        mask_thr=head.mask_thr,
        stuff_mask_thr=head.stuff_mask_thr,
        inst_ids=torch.from_numpy(fx.npz['input:instance_ids'].astype(np.int64)),
        mode=head.merge_mode,
        sem_score_thr=head.sem_score_thr,
        inst_valid=inputs['inst_valid'],
        overlap_thr=head.overlap_thr,
        no_instance_id=int(fx.sidecar['config']['default_instance_id']),
    )
    _exact('semantics', sem, fx)
    _exact('instance_ids', inst, fx)
    assert (inst == 0).any()  # the fixture's track 0 paints voxels
