"""The configs under configs/: they load with mmengine and register the plugin, every ``type`` they
name is registered in the registry that builds it, stage-2 configs start from their own stage-1
checkpoint, and the paper's configs carry the paper's values.

Checks that depend on where a value sits in a config are marked ``LAYOUT`` below; they find values
by key name anywhere in the model (``_values``) or by a structural rule (``_grid_shapes``,
``_stream_num_points``), so that moving a value inside the model does not break them.
"""

from __future__ import annotations

import ast
import copy
import glob
import math
import os.path as osp
from collections.abc import Iterator
from typing import Any

import pytest
from mmengine.config import Config

from tests.conftest import REPO_ROOT

CONFIG_DIR = osp.join(REPO_ROOT, 'configs')
CONFIGS = sorted(glob.glob(osp.join(CONFIG_DIR, '**', '*.py'), recursive=True))

# Configs that tools/demo.sh, the README and the tests name: the globs must find every one, or the
# parametrised tests below would pass on an empty list.
SHIPPED = (
    'lags/lags-2s_r50_8xb1-12e_occ3d-nus-panoptic-stage1.py',
    'lags/lags-2s_r50_8xb1-12e_occ3d-nus-panoptic-stage2.py',
    'lags/lags-2s_v99_8xb1-12e_occ3d-nus-panoptic-stage1.py',
    'lags/lags-2s_v99_8xb1-12e_occ3d-nus-panoptic-stage2.py',
    'lags/lags-2s_v99_8xb1-12e_occ3d-nus-panoptic-perframe.py',
    'lags/lags-2s_v99_8xb1-12e_occ3d-waymo-panoptic-stage1.py',
    'lags/lags-2s_v99_8xb1-12e_occ3d-waymo-panoptic-stage2.py',
    'lags/lags-2s_r50_8xb1-12e_occ3d-waymo-panoptic-stage1.py',
    'lags/lags-2s_r50_8xb1-12e_occ3d-waymo-panoptic-stage2.py',
    'lags/lags-cotr_v99_8xb1-12e_occ3d-nus-panoptic-stage1.py',
    'lags/lags-smoke_r18_1xb1-30e_synthetic-stage1.py',
    'lags/lags-smoke_r18_1xb1-8e_synthetic-stage2.py',
    'lags/lags-smoke_r18_1xb1-8e_synthetic-perframe.py',
    # SGE, the streaming successor (docs/sge.md; tests/parity/test_sge_checkpoint.py names them)
    *(
        f'sge/sge_{bb}_8xb1-12e_occ3d-{ds}-panoptic-{st}.py'
        for bb in ('v99', 'r50')
        for ds in ('nus', 'waymo')
        for st in ('f1p7', 'f3p5')
    ),
    # its CPU smoke model (tests/integration/test_sge_smoke_training.py trains both)
    'sge/sge-smoke_r18_1xb1-2e_synthetic-f1p7.py',
    'sge/sge-smoke_r18_1xb1-2e_synthetic-f3p5.py',
)


def _rel(path: str) -> str:
    return osp.relpath(path, CONFIG_DIR)


def test_there_are_configs():
    assert any(osp.basename(p) == 'default_runtime.py' for p in CONFIGS)
    found = {_rel(p) for p in CONFIGS}
    missing = [c for c in SHIPPED if c not in found]
    assert not missing, f'configs/ lacks {missing}'


@pytest.mark.parametrize('path', CONFIGS, ids=lambda p: osp.relpath(p, REPO_ROOT))
def test_config_loads(path):
    cfg = Config.fromfile(path)
    if '_base_' in path.split(osp.sep):
        return
    # Full configs run under mmdet3d's own train.py too, so they must import the plugin.
    assert cfg.get('custom_imports', {}).get('imports', [None])[0] == 'lags', path
    assert cfg.custom_imports.allow_failed_imports is False
    assert cfg.get('runner_type') == 'LaGSRunner'
    assert cfg.get('default_scope') == 'mmdet3d'


FULL_CONFIGS = [p for p in CONFIGS if '_base_' not in p.split(osp.sep)]


@pytest.mark.parametrize('path', FULL_CONFIGS, ids=lambda p: osp.basename(p))
def test_full_config_model_builds(path):
    """Every shipped model builds from its config (catches wrong keys and mismatched sizes)."""
    import torch
    from mmdet3d.registry import MODELS
    from mmengine.registry import init_default_scope

    import lags  # noqa: F401

    cfg = Config.fromfile(path)
    init_default_scope(cfg.default_scope)
    # The paper-size models are built on the meta device: the architecture without allocating and
    # initialising 100 M parameters per config (the smoke models, built for real, are tested elsewhere).
    with torch.device('meta'):
        model = MODELS.build(cfg.model)
    assert sum(p.numel() for p in model.parameters()) > 0
    if cfg.model.get('refiner') is not None:  # association baselines track without a refiner
        assert model.refiner.num_classes == len(model.decoder.thing_classes)


# ------------------------------------------------------------------------- walking config trees
def _walk(node: Any, path: tuple = ()) -> Iterator[tuple[tuple, dict]]:
    """Every dict of a config tree with its path (keys and list indices from the root)."""
    if isinstance(node, dict):
        yield path, node
        for key, value in node.items():
            yield from _walk(value, path + (key,))
    elif isinstance(node, (list, tuple)):
        for i, value in enumerate(node):
            yield from _walk(value, path + (i,))


def _dotted(path: tuple) -> str:
    return '.'.join(str(k) for k in path)


def _values(tree: Any, key: str) -> list[tuple[str, Any]]:
    """(dotted path, value) of every ``key`` anywhere in ``tree``."""
    return [(_dotted(p + (key,)), d[key]) for p, d in _walk(tree) if key in d]


def _registries_for(path: tuple) -> tuple[str, ...] | None:
    """Names of the mmdet3d registries that build the dict at ``path`` (None: any registry).

    The routing follows mmengine's Runner: the model and its sub-configs are built from MODELS
    (mmdet-style matching costs and assigners from TASK_UTILS), datasets / pipelines / samplers from
    their registries, and so on. A type registered, but in the wrong registry (a transform inside
    the model), is an error.
    """
    keys = [k for k in path if isinstance(k, str)]
    if not keys:
        return None
    root, last = keys[0], keys[-1]
    if any(k.endswith('pipeline') for k in keys):
        return ('TRANSFORMS',)
    if last in ('sampler', 'batch_sampler'):
        return ('DATA_SAMPLERS',)
    if last == 'dataset':
        return ('DATASETS',)
    if last == 'init_cfg':
        return ('WEIGHT_INITIALIZERS',)
    if root == 'model':
        return ('MODELS', 'TASK_UTILS')
    if root.endswith('_evaluator'):
        return ('METRICS', 'EVALUATOR')
    if root == 'optim_wrapper':
        return ('OPTIMIZERS',) if last == 'optimizer' else ('OPTIM_WRAPPERS',)
    if root == 'param_scheduler':
        return ('PARAM_SCHEDULERS',)
    if root in ('default_hooks', 'custom_hooks'):
        return ('HOOKS',)
    if root in ('train_cfg', 'val_cfg', 'test_cfg'):
        return ('LOOPS',)
    if root == 'log_processor':
        return ('LOG_PROCESSORS',)
    if root == 'visualizer':
        return ('VISBACKENDS',) if 'vis_backends' in keys else ('VISUALIZERS',)
    return None  # e.g. a base's shared variable (`lags_tracker`): any registry


_ALL_REGISTRIES = (
    'MODELS', 'TASK_UTILS', 'DATASETS', 'TRANSFORMS', 'DATA_SAMPLERS', 'METRICS', 'EVALUATOR',
    'OPTIMIZERS', 'OPTIM_WRAPPERS', 'PARAM_SCHEDULERS', 'HOOKS', 'LOOPS', 'LOG_PROCESSORS',
    'VISUALIZERS', 'VISBACKENDS', 'WEIGHT_INITIALIZERS',
)  # fmt: skip


def unregistered_types(cfg: dict) -> list[str]:
    """Messages for every ``type`` of ``cfg`` that its registry (after ``import lags``) cannot resolve."""
    import mmdet3d.registry as reg

    import lags  # noqa: F401

    errors = []
    for path, node in _walk(cfg):
        name = node.get('type')
        if name is None:
            continue
        if not isinstance(name, str):
            if not callable(name):
                errors.append(f'{_dotted(path)}.type = {name!r} is neither a name nor a class')
            continue
        names = _registries_for(path) or _ALL_REGISTRIES
        if not any(getattr(reg, r).get(name) is not None for r in names):
            errors.append(f'{_dotted(path)}.type = {name!r} is not registered in mmdet3d {"/".join(names)}')
    if cfg.get('runner_type') is not None and reg.RUNNERS.get(cfg['runner_type']) is None:
        errors.append(f'runner_type = {cfg["runner_type"]!r} is not registered in mmdet3d RUNNERS')
    return errors


def test_the_type_walk_catches_unknown_and_misplaced_types():
    good = dict(
        model=dict(type='LaGS', decoder=dict(type='TrackOccDecoder', norm=dict(type='BN'))),
        train_dataloader=dict(
            sampler=dict(type='DefaultSampler'),
            dataset=dict(type='Occ3DPanopticNuScenesDataset', pipeline=[dict(type='LaGSImageAug')]),
        ),
        optim_wrapper=dict(type='LaGSBF16OptimWrapper', optimizer=dict(type='AdamW')),
        runner_type='LaGSRunner',
    )
    assert unregistered_types(good) == []
    bad = dict(
        model=dict(type='LaGS', decoder=dict(type='NoSuchDecoder'), head=dict(type='LaGSImageAug')),
        train_dataloader=dict(dataset=dict(type='LaGS')),
        runner_type='NoSuchRunner',
    )
    errors = unregistered_types(bad)
    assert len(errors) == 4, errors
    assert any("model.decoder.type = 'NoSuchDecoder'" in e for e in errors)
    # registered, but as a transform: the model cannot build it
    assert any("model.head.type = 'LaGSImageAug'" in e and 'MODELS' in e for e in errors)
    assert any("train_dataloader.dataset.type = 'LaGS'" in e and 'DATASETS' in e for e in errors)


@pytest.mark.parametrize('path', CONFIGS, ids=_rel)
def test_every_type_resolves_in_its_registry(path):
    cfg = Config.fromfile(path).to_dict()
    errors = unregistered_types(cfg)
    assert not errors, f'{_rel(path)}:\n  ' + '\n  '.join(errors)


# ---------------------------------------------------------------- stage 2 starts from stage 1
# `make demo` (tools/demo.sh) trains the smoke stage 1 into this work dir, not work_dirs/<config name>.
DEMO_STAGE1_WORK_DIRS = {'lags-smoke_r18_1xb1-30e_synthetic-stage1.py': 'work_dirs/demo/stage1'}


def _bases(path: str) -> list[str]:
    """Absolute paths of the ``_base_`` files a config names (read from its source, not merged)."""
    with open(path) as f:
        tree = ast.parse(f.read(), path)
    for stmt in tree.body:
        if isinstance(stmt, ast.Assign) and any(getattr(t, 'id', None) == '_base_' for t in stmt.targets):
            bases = ast.literal_eval(stmt.value)
            bases = [bases] if isinstance(bases, str) else list(bases)
            return [osp.normpath(osp.join(osp.dirname(path), b)) for b in bases]
    return []


#: Names of the full stage-1 configs (LaGS ``*-stage1.py``, SGE ``*-f1p7.py``).
STAGE1_SUFFIXES = ('stage1.py', '-f1p7.py')


def _stage1_ancestor(path: str) -> str | None:
    """The nearest full stage-1 config ``path`` inherits from (breadth first over ``_base_``)."""
    todo, seen = list(_bases(path)), set()
    while todo:
        base = todo.pop(0)
        if base in seen:
            continue
        seen.add(base)
        if base.endswith(STAGE1_SUFFIXES) and '_base_' not in _rel(base).split(osp.sep):
            return base
        todo.extend(_bases(base))
    return None


def _without_test_seeds(encoder: dict) -> dict:
    encoder = copy.deepcopy(dict(encoder))
    for stream in dict(encoder.get('streams') or {}).values():
        sampler = stream.get('sampler')
        if isinstance(sampler, dict):
            sampler.pop('test_seed', None)
            if not sampler:
                stream.pop('sampler')
    return encoder


def _without_learned_query_feats(decoder: dict) -> dict:
    decoder = copy.deepcopy(dict(decoder))
    decoder.pop('learned_query_feats', None)
    return decoder


@pytest.mark.parametrize('path', FULL_CONFIGS, ids=_rel)
def test_stage2_loads_its_own_stage1_checkpoint(path):
    cfg = Config.fromfile(path)
    where = _rel(path)
    if cfg.model.get('tracker') is None:  # stage 1 (no tracker) trains from the image backbone up
        assert cfg.get('load_from') is None, f'{where}: a stage-1 config has load_from={cfg.load_from!r}'
        return
    stage1 = _stage1_ancestor(path)
    assert stage1 is not None, f'{where}: a tracking (stage-2) config must inherit a *-stage1.py config'
    s1 = Config.fromfile(stage1)
    name = osp.basename(stage1)
    work_dir = DEMO_STAGE1_WORK_DIRS.get(name, f'work_dirs/{osp.splitext(name)[0]}')
    expected = f'{work_dir}/epoch_{s1.train_cfg.max_epochs}.pth'
    assert cfg.load_from == expected, f'{where}: load_from={cfg.load_from!r}, stage 1 {name} saves {expected}'
    # The checkpoint fits: every stage-1 module is configured alike in stage 2 (stage 2 only adds
    # modules, e.g. the tracker, and the released decoder's learned query features, which
    # load_from_partial lets start fresh), and images are normalised alike.
    for key, value in s1.model.items():
        if key == 'type':  # a video model (LaGSTracking, LaGSAssociationTracker) subclasses LaGS
            continue
        if key == 'warmup_frames':  # SGE's warm-up length per stage (f1p7 7, f3p5 5) holds no weight
            continue
        if key == 'panoptic_fusion_head':  # the merge holds no weight (Per-Frame: its own score_thr)
            continue
        if key == 'data_preprocessor':
            value = {k: v for k, v in value.items() if k != 'type'}
            got = {k: v for k, v in cfg.model[key].items() if k != 'type'}
        elif key == 'encoder':
            # the test-time sampling seed (a baseline's seeded_test_sampling) holds no weight
            value, got = (_without_test_seeds(d) for d in (value, cfg.model.get(key)))
        elif key == 'decoder':
            got = cfg.model.get(key)
            # stage 2 may learn the instance query features (the decoder's default), which start fresh
            if [d.get('learned_query_feats', True) for d in (value, got)] == [False, True]:
                value, got = (_without_learned_query_feats(d) for d in (value, got))
                assert 'decoder.head.inst_content.' in cfg.load_from_partial.allow_missing, where
        else:
            got = cfg.model.get(key)
        assert got == value, f'{where}: model.{key} differs from {name}: {got} != {value}'


PERFRAME_CONFIGS = [p for p in FULL_CONFIGS if p.endswith('-perframe.py')]


@pytest.mark.parametrize('path', PERFRAME_CONFIGS, ids=_rel)
def test_per_frame_is_its_stage2_model_without_the_tracking_parts(path):
    """A ``*-perframe.py`` config tests the stage-2 weights of its sibling ``*-stage2.py``: the same
    single-frame model (every key but the tracking parts), the Per-Frame associator, and a checkpoint
    fit that ignores only the refiner the weights carry."""
    stage2 = path.replace('-perframe.py', '-stage2.py')
    cfg, s2 = Config.fromfile(path), Config.fromfile(stage2)
    assert cfg.model.type == 'LaGSAssociationTracker' and s2.model.type == 'LaGSTracking'
    assert cfg.model.tracker == dict(type='LaGSPerFrameAssociator')
    # frames instead of clips: the preprocessor's type only
    assert {**cfg.model.data_preprocessor, 'type': 0} == {**s2.model.data_preprocessor, 'type': 0}
    tracking = {'type', 'tracker', 'refiner', 'refiner_loss', 'data_preprocessor', 'panoptic_fusion_head'}
    for key in (set(cfg.model) | set(s2.model)) - tracking:
        assert cfg.model.get(key) == s2.model.get(key), f'{_rel(path)}: model.{key} differs from stage 2'
    # the merge keeps an instance where a LaGS track would be born, and is otherwise the same
    fusion = dict(cfg.model.panoptic_fusion_head)
    assert fusion.pop('score_thr') == s2.model.tracker.birth_score_thr
    assert {k: v for k, v in s2.model.panoptic_fusion_head.items() if k != 'score_thr'} == fusion
    assert tuple(cfg.load_from_partial.allow_unexpected) == ('refiner.',)


def test_stage1_pairing_sees_a_wrong_checkpoint(tmp_path):
    lags_dir = osp.join(CONFIG_DIR, 'lags')
    src = osp.join(lags_dir, 'lags-2s_v99_8xb1-12e_occ3d-nus-panoptic-stage2.py')
    assert _stage1_ancestor(src) == osp.join(lags_dir, 'lags-2s_v99_8xb1-12e_occ3d-nus-panoptic-stage1.py')
    with open(src) as f:
        text = f.read()
    # the same stage 2 (bases made absolute), but loading the R-50 stage-1 checkpoint
    text = text.replace("'../", f"'{CONFIG_DIR}/").replace("'./", f"'{lags_dir}/")
    text = text.replace("'work_dirs/lags-2s_v99", "'work_dirs/lags-2s_r50")
    copy = tmp_path / osp.basename(src)
    copy.write_text(text)
    with pytest.raises(AssertionError, match='load_from=.*lags-2s_r50'):
        test_stage2_loads_its_own_stage1_checkpoint(str(copy))


# ------------------------------------------------------------------------ the paper's values
# Keys that hold a grid range: (x_min, y_min, z_min, x_max, y_max, z_max) in metres.
RANGE_KEYS = ('range', 'occ_range', 'grid_range')


def _ranges(node: dict) -> tuple[float, ...] | None:
    """The grid range a config dict states (by one of RANGE_KEYS or grid_min + grid_max), or None."""
    for key in RANGE_KEYS:
        if key in node:
            return tuple(float(v) for v in node[key])
    if 'grid_min' in node and 'grid_max' in node:
        return tuple(float(v) for v in (*node['grid_min'], *node['grid_max']))
    return None


def _grid_ranges(model: dict) -> dict[str, tuple[float, ...]]:
    """Every grid range stated anywhere in the model config, by dotted path."""
    return {_dotted(p) or 'model': r for p, d in _walk(model) if (r := _ranges(d)) is not None}


def _grid_shapes(model: dict) -> dict[str, tuple[int, ...]]:
    """(X, Y, Z) of every model dict stating a range and a voxel size (``model.grid`` since issue 16;
    before it the view transformer and the encoder)."""
    shapes = {}
    for path, node in _walk(model):
        rng = _ranges(node)
        if rng is None or 'voxel_size' not in node:
            continue
        counts = [(rng[i + 3] - rng[i]) / float(node['voxel_size'][i]) for i in range(3)]
        assert all(math.isclose(c, round(c), rel_tol=1e-6) for c in counts), (path, rng, node['voxel_size'])
        shapes[_dotted(path) or 'model'] = tuple(round(c) for c in counts)
    return shapes


def _label_grid_shapes(cfg) -> dict[str, tuple[int, ...]]:
    """``grid_shape`` of every transform that loads occupancy labels, by dataloader and step."""
    out = {}
    for split in ('train_dataloader', 'val_dataloader', 'test_dataloader'):
        for p, value in _values(cfg[split].dataset.pipeline, 'grid_shape'):
            out[f'{split}.dataset.pipeline.{p}'] = tuple(value)
    return out


def _stream_num_points(model: dict) -> list[int]:
    """Gaussians per encoder stream. LAYOUT: a stream is a dict directly under ``streams`` (a dict
    keyed 'fine' / 'coarse' since issue 16, a list before); ``num_points`` deeper down (the SCA's
    sampling points) is not a Gaussian count."""
    return sorted(v for p, v in _values(model, 'num_points') if p.split('.')[-3] == 'streams')


@pytest.mark.parametrize('path', FULL_CONFIGS, ids=_rel)
def test_model_and_labels_share_one_grid(path):
    cfg = Config.fromfile(path)
    ranges = _grid_ranges(cfg.model)
    assert ranges, f'{_rel(path)}: no grid range found in the model'
    assert len(set(ranges.values())) == 1, f'{_rel(path)}: the model states different grid ranges {ranges}'
    shapes = _grid_shapes(cfg.model)
    assert shapes and len(set(shapes.values())) == 1, f'{_rel(path)}: grid shapes {shapes}'
    # LAYOUT: the label loader of each dataloader states grid_shape (see _label_grid_shapes).
    labels = _label_grid_shapes(cfg)
    assert len(labels) == 3, f'{_rel(path)}: expected one label loader per dataloader, got {labels}'
    (model_shape,) = set(shapes.values())
    assert set(labels.values()) == {model_shape}, f'{_rel(path)}: model grid {shapes} vs labels {labels}'


def test_grid_helpers_read_both_layouts():
    # the per-module keys before issue 16 and its model.grid give the same answer
    old = dict(
        view_transformer=dict(
            grid_min=[-40.0, -40.0, -1.0], grid_max=[40.0, 40.0, 5.4], voxel_size=[0.4] * 3
        ),
        encoder=dict(occ_range=[-40.0, -40.0, -1.0, 40.0, 40.0, 5.4], voxel_size=[0.4] * 3),
        decoder=dict(occ_range=[-40.0, -40.0, -1.0, 40.0, 40.0, 5.4]),
    )
    new = dict(grid=dict(range=[-40.0, -40.0, -1.0, 40.0, 40.0, 5.4], voxel_size=[0.4] * 3, frame='ego'))
    for model in (old, new):
        assert set(_grid_shapes(model).values()) == {(200, 200, 16)}
        assert len(set(_grid_ranges(model).values())) == 1
    old['decoder']['occ_range'] = [-40.0, -40.0, -1.0, 40.0, 40.0, 6.2]
    assert len(set(_grid_ranges(old).values())) == 2
    fine = dict(level=0, num_points=8192, layer=dict(sca_cfg=dict(num_points=8)))
    coarse = dict(level=2, num_points=512)
    assert _stream_num_points(dict(encoder=dict(streams=[fine, coarse]))) == [512, 8192]
    assert _stream_num_points(dict(encoder=dict(streams=dict(fine=fine, coarse=coarse)))) == [512, 8192]


# The paper's LaGS-2s (Sec. 4 and the supplementary's implementation details).
PAPER_EMBED_DIMS = 256
PAPER_INSTANCE_QUERIES, PAPER_SEMANTIC_QUERIES = 500, 100
PAPER_GAUSSIANS = [512, 8192]  # coarse (V2) and fine (V0) streams
PAPER_GRID = (200, 200, 16)
PAPER_VOXEL_SIZE = (0.4, 0.4, 0.4)
PAPER_LAYERS = 4  # encoder and decoder
PAPER_LR, PAPER_WEIGHT_DECAY, PAPER_CLIP, PAPER_EPOCHS = 2e-4, 0.01, 35, 12
PAPER_CLIP_FRAMES = 3  # stage-2 training clips

PAPER_CONFIGS = [p for p in FULL_CONFIGS if osp.basename(p).startswith(('lags-2s_', 'lags-cotr_'))]


def _only(model: dict, key: str, where: str) -> Any:
    """The one value every ``key`` anywhere in ``model`` has; fails naming the paths that differ or
    that there is none."""
    values = _values(model, key)
    assert values, f'{where}: no {key!r} in the model'
    distinct = {v if not isinstance(v, list) else tuple(v) for _, v in values}
    assert len(distinct) == 1, f'{where}: {key!r} differs: {values}'
    return values[0][1]


@pytest.mark.parametrize('path', PAPER_CONFIGS, ids=_rel)
def test_paper_configs_carry_the_paper_values(path):
    cfg = Config.fromfile(path)
    where, model = _rel(path), cfg.model.to_dict()
    # Found by key name anywhere in the model (any layout).
    assert _only(model, 'embed_dims', where) == PAPER_EMBED_DIMS
    assert _only(model, 'num_instance_queries', where) == PAPER_INSTANCE_QUERIES
    assert _only(model, 'num_semantic_queries', where) == PAPER_SEMANTIC_QUERIES
    assert set(_grid_shapes(model).values()) == {PAPER_GRID}, where
    for p, size in _values(model, 'voxel_size'):
        assert tuple(size) == PAPER_VOXEL_SIZE, f'{where}: {p} = {size}'
    # mmengine's own schedule keys.
    assert cfg.optim_wrapper.optimizer.lr == PAPER_LR, where
    assert cfg.optim_wrapper.optimizer.weight_decay == PAPER_WEIGHT_DECAY, where
    stage2 = cfg.model.type == 'LaGSTracking'  # trained on clips (a Per-Frame config tests its weights)
    if not stage2:
        assert cfg.optim_wrapper.clip_grad.max_norm == PAPER_CLIP, where
    else:  # the release clips gradients in stage 1 only
        assert cfg.optim_wrapper.clip_grad is None, where
    assert cfg.train_cfg.max_epochs == PAPER_EPOCHS, where
    if stage2:
        assert cfg.train_dataloader.dataset.num_frames == PAPER_CLIP_FRAMES, where
    if model['encoder']['type'] == 'COTREncoder':
        return
    # LAYOUT: the encoder's streams (see _stream_num_points) and the two num_layers keys.
    assert _stream_num_points(model) == PAPER_GAUSSIANS, where
    assert model['encoder']['num_layers'] == PAPER_LAYERS, where
    assert model['decoder']['num_layers'] == PAPER_LAYERS, where
