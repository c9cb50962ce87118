"""Parity of PFTrackRefiner, the released ST-Refiner (converted ``st_reasoner.`` weights), with the
official fixture (5 tracks, history 3, future 8): its reasoning on the fixture's tensors and its
track-instance entry point."""

from __future__ import annotations

import pytest
import torch
from mmdet3d.registry import MODELS

import lags  # noqa: F401  (registration)
from lags.models.task_modules import RELEASED_CODE_SIZE, released_code_to_boxes
from lags.release import ReleasedKeyError
from lags.release.st_reasoner import convert_st_reasoner
from lags.structures import GridSpec, LaGSTrackInstances
from tests.parity.official import EXPERIMENTS, Fixture, block_param_count, load_manifest, official_state

STAGE = 'st_reasoner'
PREFIX = 'st_reasoner.'
#: (rtol, atol_scale) per dtype (FIXTURES.md: attention stages ~1e-8 in float64; 1e-5 in float32).
TOLERANCES = {torch.float64: (1e-8, 1e-10), torch.float32: (1e-5, 1e-5)}
#: The released nuScenes occupancy grid (voxel range), the frame our reference points are normalised in.
GRID = GridSpec((-40.0, -40.0, -1.0, 40.0, 40.0, 5.4), (0.4, 0.4, 0.4))


def _check_mask(fixture: Fixture, name: str, ours: torch.Tensor) -> None:
    """Boolean outputs stored without a ``:shape`` entry."""
    ref = torch.from_numpy(fixture.npz[f'output:{name}'])
    assert ref.dtype == torch.bool and torch.equal(ours, ref), f'{STAGE}:{name} differs'


def _refiner_cfg(fixture: Fixture, num_classes: int | None = None) -> dict:
    cfg = fixture.sidecar['config']
    # the released box code is the only one the box branch regresses
    assert cfg['code_size'] == RELEASED_CODE_SIZE, cfg['code_size']
    return dict(
        type='PFTrackRefiner',
        grid=GRID,
        embed_dims=cfg['embed_dims'],
        num_history=cfg['hist_len'],
        num_future=cfg['fut_len'],
        num_classes=cfg['num_classes'] if num_classes is None else num_classes,
        num_reg_fcs=cfg['num_reg_fcs'],
        pc_range=cfg['pc_range'],
    )


def _build(fixture: Fixture, dtype: torch.dtype) -> torch.nn.Module:
    model = MODELS.build(_refiner_cfg(fixture))
    state = official_state(fixture.prefixes, seed=fixture.seed)
    model.load_state_dict(convert_st_reasoner(state), strict=True)
    return model.to(dtype).eval()


def _shifted(fixture: Fixture, dtype: torch.dtype) -> dict[str, torch.Tensor]:
    """The fixture's inputs after the frame shift: the current query as the newest memory slot."""
    query = fixture.input('cache_query_feats', dtype)
    pad = fixture.input('hist_padding_masks')
    return dict(
        query=query,
        query_pos=fixture.input('cache_query_embeds', dtype),
        ref_points=fixture.input('cache_reference_points', dtype),
        memory=torch.cat([fixture.input('hist_embeds', dtype)[:, 1:], query[:, None]], 1),
        memory_pad=torch.cat([pad[:, 1:], torch.zeros_like(pad[:, :1])], 1),
        cls_logits=fixture.input('cache_logits', dtype),
        box_code=fixture.input('cache_bboxes', dtype),
    )


@pytest.mark.parametrize('dtype', [torch.float64, torch.float32], ids=['fp64', 'fp32'])
def test_st_reasoner_matches_fixture(dtype):
    fixture = Fixture(STAGE)
    rtol, atol_scale = TOLERANCES[dtype]
    model = _build(fixture, dtype)
    inputs = _shifted(fixture, dtype)
    with torch.no_grad():
        out = model.reason(**inputs)
    assert out.refined.all()  # the newest slot is always filled after the shift
    ours = {
        'ts_pe_hist': out.history_time_pos,
        'hist_temporal_transformer:out': out.temporal,
        'spatial_transformer:out': out.spatial,
        'cache_query_feats': out.query,
        'hist_embeds': out.memory,
        'cache_logits': out.cls_logits,
        'cache_scores': out.scores,
        'cache_reference_points': out.ref_points,
        'cache_bboxes': out.box_code,
        'fut_temporal_transformer:out': out.future_query,
        'fut_embeds': out.future_query,
        'cache_motion_predictions': out.motion,
    }
    for name, value in ours.items():
        fixture.check(name, value, rtol=rtol, atol_scale=atol_scale)


def test_frame_shift_bookkeeping_matches_fixture():
    """The shift the refiner's input follows: history rolls with the newest slot filled, the first
    future step becomes the current prediction."""
    fixture = Fixture(STAGE)
    pad = fixture.input('hist_padding_masks')
    rolled_pad = torch.cat([pad[:, 1:], torch.zeros_like(pad[:, :1])], 1)
    _check_mask(fixture, 'hist_padding_masks_after', rolled_pad)
    ref = fixture.input('cache_reference_points')
    hist_xyz = torch.cat([fixture.input('hist_xyz')[:, 1:], ref[:, None]], 1)
    fixture.check('hist_xyz', hist_xyz, rtol=0, atol_scale=0)
    fixture.check('reference_points', fixture.input('fut_xyz')[:, 0], rtol=0, atol_scale=0)
    fixture.check('bboxes', fixture.input('fut_bboxes')[:, 0], rtol=0, atol_scale=0)


@pytest.mark.parametrize('dtype', [torch.float64, torch.float32], ids=['fp64', 'fp32'])
def test_released_refiner_on_track_instances_matches_fixture(dtype):
    """The detector's entry point: the fixture's tracks as LaGSTrackInstances (reference points in
    the grid frame), as the paper configs build the refiner (configs/_base_/models/lags_tracking.py)."""
    fixture = Fixture(STAGE)
    rtol, atol_scale = TOLERANCES[dtype]
    cfg = _refiner_cfg(fixture)
    refiner = MODELS.build(dict(cfg, num_heads=8, ffn_dims=1024, dropout=0.0))
    state = official_state(fixture.prefixes, seed=fixture.seed)
    refiner.load_state_dict(convert_st_reasoner(state), strict=True)
    refiner = refiner.to(dtype).eval()

    pc = torch.tensor(cfg['pc_range'], dtype=torch.float64)
    ref_metric = pc[:3] + fixture.input('cache_reference_points') * (pc[3:] - pc[:3])
    grid_lo = torch.tensor(GRID.range[:3], dtype=torch.float64)
    grid_size = torch.tensor(GRID.range[3:], dtype=torch.float64) - grid_lo
    query = fixture.input('cache_query_feats', dtype)
    boxes = released_code_to_boxes(fixture.input('cache_bboxes'))
    inst = LaGSTrackInstances.from_detections(
        query,
        ((ref_metric - grid_lo) / grid_size).to(dtype),
        boxes.to(dtype),
        fixture.input('cache_logits', dtype),
        num_history=cfg['num_history'],
        num_future=cfg['num_future'],
    ).replace(hist_query=fixture.input('hist_embeds', dtype), hist_valid=~fixture.input('hist_padding_masks'))
    with torch.no_grad():
        out = refiner(inst, fixture.input('cache_query_embeds', dtype))
    fixture.check('cache_query_feats', out.query, rtol=rtol, atol_scale=atol_scale)
    fixture.check('hist_embeds', out.hist_query, rtol=rtol, atol_scale=atol_scale)
    fixture.check('cache_logits', out.cls_logits, rtol=rtol, atol_scale=atol_scale)
    fixture.check('cache_scores', out.scores, rtol=rtol, atol_scale=atol_scale)
    _check_mask(fixture, 'hist_padding_masks_after', ~out.hist_valid)
    motion = fixture.npz['output:cache_motion_predictions']
    torch.testing.assert_close(
        out.future_motion.double(),
        torch.from_numpy(motion),
        rtol=rtol,
        atol=atol_scale * abs(motion).max(),
    )
    # Boxes and reference points: the official code decoded, then the centre in the grid frame.
    ref_boxes = released_code_to_boxes(torch.from_numpy(fixture.npz['output:cache_bboxes']))
    torch.testing.assert_close(
        out.boxes.double(), ref_boxes, rtol=rtol, atol=atol_scale * float(ref_boxes.abs().max())
    )
    ref_pc = torch.from_numpy(fixture.npz['output:cache_reference_points'])
    ref_grid = (pc[:3] + ref_pc * (pc[3:] - pc[:3]) - grid_lo) / grid_size
    torch.testing.assert_close(out.ref_points.double(), ref_grid, rtol=rtol, atol=atol_scale)


def test_converter_rejects_unknown_and_maps_every_key():
    fixture = Fixture(STAGE)
    state = official_state(fixture.prefixes, seed=fixture.seed)
    model = MODELS.build(_refiner_cfg(fixture))
    assert set(convert_st_reasoner(state)) == set(model.state_dict())
    with pytest.raises(ReleasedKeyError, match='track_cls.9.weight'):
        convert_st_reasoner({**state, 'track_cls.9.weight': torch.zeros(1)})


@pytest.mark.parametrize('name', [n for n, (_, _, stage) in EXPERIMENTS.items() if stage == 'stage2'])
def test_param_count_matches_manifest(name):
    manifest = load_manifest(name)
    dataset = EXPERIMENTS[name][1]
    fixture = Fixture(STAGE)
    model = MODELS.build(_refiner_cfg(fixture, num_classes=10 if dataset == 'nus' else 3))
    ours = sum(p.numel() for p in model.parameters())
    assert ours == block_param_count(manifest, PREFIX), name
    # and strict loading of that manifest's keys and shapes
    model.load_state_dict(convert_st_reasoner(official_state([PREFIX], seed='B', manifest=manifest)))
