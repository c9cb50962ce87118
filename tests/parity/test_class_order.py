"""Class order end to end: a released-layout checkpoint's instance logit k becomes the Occ3D class of
the release's detection class k, through ``tools/convert_official_checkpoint.py``, our decoder's and
our ST-Refiner's class heads and our panoptic merge, for nuScenes and Waymo.

The release orders its instance logits (the tracking head's ``cls_decoder_instance`` and the
ST-Refiner's ``track_cls``) as the *detection* classes of its data config and maps them by name to
the occupancy classes (``PanopticMaskPredictor``: ``build_label_map(instance_labels,
target_labels.all)``). Our configs say the same with ``thing_classes`` (logit k is class
``thing_classes[k]``), so the converter copies the rows unpermuted.

The synthesised checkpoint (every manifest entry, zeros stored as 1-element expanded tensors so the
file is small) makes both class MLPs pass a one-hot query feature through: Linear = identity,
LayerNorm = (1, 0), the last Linear = the first K rows of the identity with bias -2, so query q's
logit q dominates. Query q's mask fires on voxel (q, 0, 0) only.
"""

from __future__ import annotations

import os.path as osp

import pytest
import torch
from mmdet3d.registry import MODELS
from mmengine.config import Config
from mmengine.registry import init_default_scope

from lags.datasets.occ3d_classes import OCC3D_NUSCENES_CLASSES, OCC3D_WAYMO_CLASSES
from tests.apis.world import tool
from tests.conftest import REPO_ROOT
from tests.parity.official import FIXTURE_DIR, load_manifest

#: The release's detection orders (robot-learning-freiburg/LaGS @ c9d4d3a):
#: config/experiment/lags/data/nuscenes-occupancy.yaml ``labels.detection.order`` (overriding
#: config/data/labels/detection/nuscenes.yaml) and config/data/labels/detection/waymo.yaml ``order``.
RELEASE_DETECTION_ORDER = {
    'nus': (
        'car',
        'truck',
        'bus',
        'trailer',
        'motorcycle',
        'bicycle',
        'pedestrian',
        'construction_vehicle',
        'traffic_cone',
        'barrier',
    ),
    'waymo': ('vehicle', 'pedestrian', 'cyclist'),
}
OCC_CLASSES = {'nus': OCC3D_NUSCENES_CLASSES, 'waymo': OCC3D_WAYMO_CLASSES}
#: The smallest released tracking checkpoints (they hold the ST-Refiner) and their paper configs.
RELEASES = {
    'nus': ('lags_2s-r50-nusc-f3', 'lags-2s_r50_8xb1-12e_occ3d-nus-panoptic-stage2.py'),
    'waymo': ('lags_2s-r50-waymo-f3', 'lags-2s_r50_8xb1-12e_occ3d-waymo-panoptic-stage2.py'),
}
#: The two released class MLPs (Linear, LayerNorm, ReLU, Linear, LayerNorm, ReLU, Linear).
CLASS_MLPS = ('tracking_head.cls_decoder_instance', 'st_reasoner.track_cls')
#: Feature scale of the one-hot queries and bias of the class logits (query q: logit q ~ 14, others -2).
FEATURE_SCALE, LOGIT_BIAS = 10.0, -2.0


def expected_classes(dataset: str) -> list[int]:
    """Occ3D id of each release instance logit, by name (the release's ``build_label_map``)."""
    names = list(OCC_CLASSES[dataset])
    return [names.index(n) for n in RELEASE_DETECTION_ORDER[dataset]]


def test_nuscenes_order_agrees_with_the_merge_fixture():
    """The panoptic_merge fixture records the same order and map (where the fixtures are present)."""
    import json

    path = osp.join(FIXTURE_DIR, 'panoptic_merge.json')
    if not osp.isfile(path):
        pytest.skip(f'{path} is absent')
    with open(path) as f:
        cfg = json.load(f)['config']
    assert tuple(cfg['instance_labels_logit_order']) == RELEASE_DETECTION_ORDER['nus']
    assert [cfg['target_labels'].index(n) for n in cfg['instance_labels_logit_order']] == expected_classes(
        'nus'
    )


def _release_checkpoint(manifest: dict) -> dict:
    """Every manifest entry as zeros (expanded: no memory, a small file), the class MLPs as above."""
    state = {}
    for entry in manifest['entries']:
        dtype = torch.int64 if entry['dtype'].startswith('int') else torch.float32
        state[entry['name']] = torch.zeros((), dtype=dtype).expand(entry['shape'])
    for mlp in CLASS_MLPS:
        width = state[f'{mlp}.0.weight'].shape[1]
        for layer in ('0', '3'):
            state[f'{mlp}.{layer}.weight'] = torch.eye(width)
        for norm in ('1', '4'):
            state[f'{mlp}.{norm}.weight'] = torch.ones(width)
        num_classes = state[f'{mlp}.6.weight'].shape[0]
        state[f'{mlp}.6.weight'] = torch.eye(num_classes, width)
        state[f'{mlp}.6.bias'] = torch.full((num_classes,), LOGIT_BIAS)
    return dict(state_dict=state, epoch=11, global_step=1, **{'pytorch-lightning_version': '2.6.6'})


def _decoded(logits: torch.Tensor, num_sem: int) -> tuple[dict, torch.Tensor]:
    """A decoder output of K instance queries with these logits, query q's mask on voxel (q, 0, 0)
    only, and one semantic query that nothing keeps; and the matching (1, K, X, Y, Z) volume."""
    num = logits.shape[0]
    volume = torch.zeros(1, num, num, 2, 2)
    volume[0, torch.arange(num), torch.arange(num), 0, 0] = FEATURE_SCALE  # channel q at voxel (q, 0, 0)
    layer = dict(
        inst_cls_logits=logits[None],
        inst_mask_embed=torch.eye(num)[None],
        inst_boxes=torch.zeros(1, num, 10),
        sem_cls_logits=torch.full((1, 1, num_sem), -10.0),
        sem_mask_embed=torch.zeros(1, 1, num),
    )
    return layer, volume


@pytest.mark.parametrize('dataset', sorted(RELEASES))
def test_instance_logit_k_becomes_the_release_class_k(dataset, tmp_path):
    name, config = RELEASES[dataset]
    config = osp.join(REPO_ROOT, 'configs', 'lags', config)
    src, dst = tmp_path / f'{name}.ckpt', tmp_path / 'converted.pth'
    torch.save(_release_checkpoint(load_manifest(name)), src)
    tool('convert_official_checkpoint').main([str(src), str(dst), '--config', config])

    cfg = Config.fromfile(config)
    init_default_scope(cfg.get('default_scope', 'mmdet3d'))
    model = MODELS.build(cfg.model).eval()
    model.load_state_dict(torch.load(dst, weights_only=False)['state_dict'], strict=True)
    expected = expected_classes(dataset)
    num = len(expected)
    assert list(model.decoder.thing_classes) == expected  # the config's mapping
    feats = FEATURE_SCALE * torch.eye(num, model.decoder.embed_dims)  # query q: one-hot q
    heads = {
        'decoder': model.decoder.head.inst_cls_head,
        'refiner': model.refiner.reasoner.cls_branch,
    }
    fusion = model.panoptic_fusion_head
    num_sem = fusion.classes.num_semantic
    for which, head in heads.items():
        with torch.no_grad():
            logits = head(feats)
        # the converter copied the rows unpermuted: query q's dominant logit is row q
        assert logits.argmax(1).tolist() == list(range(num)), which
        layer, volume = _decoded(logits, num_sem)
        if which == 'decoder':
            [out] = fusion(dict(layers=[layer]), volume)
        else:  # the refined logits reach the merge as the tracker's reported tracks
            probs, ids = fusion.tracked_scores(num, num, torch.arange(num), torch.arange(1, num + 1), logits)
            [out] = fusion(dict(layers=[layer]), volume, inst_ids=[ids], inst_probs=[probs])
        painted = out['pano_sem'][torch.arange(num), 0, 0]
        assert painted.tolist() == expected, f'{dataset} {which}: logit k -> {painted.tolist()}'
        assert out['pano_inst'][torch.arange(num), 0, 0].tolist() == list(range(1, num + 1))
        assert out['inst_labels'].tolist() == expected, which
        rest = torch.ones_like(out['pano_sem'], dtype=torch.bool)
        rest[torch.arange(num), 0, 0] = False
        assert (out['pano_sem'][rest] == fusion.classes.free).all()
