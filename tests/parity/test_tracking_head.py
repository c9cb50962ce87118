"""Parity of the released tracking head (``tracking_head.`` + model-level instance queries) with the
official forward fixture, in float64 and float32, and its parameter counts against the manifests."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lags.models.decoders import LaGSDualStreamTrackingHead
from lags.release.tracking_head import TOP_LEVEL_PREFIXES, convert_tracking_head
from tests.parity.official import EXPERIMENTS, Fixture, block_param_count, load_manifest, official_state

STAGE = 'tracking_head'
#: float32 rounding (2**-24) of the stored intermediates, with a factor-2 margin.
FLOAT32_STORAGE_RTOL = 2.0**-23
_OPS = (
    ('self_attn', 'SelfAttentionOp_'),
    ('img_attn', 'CrossAttentionOp_img'),
    ('voxel_attn', 'MultiScaleDeformableCrossAttention3dOp_voxel-{stream}'),
    ('gauss_attn', 'CrossAttentionOp_keypoint'),
    ('stream_attn', 'CrossAttentionOp_{other}'),
    ('ffn', 'FeedForwardOp_'),
)


def _head_cfg(sidecar: dict, learned_query_feats: bool = True) -> dict:
    cfg = sidecar['config']
    return dict(
        num_semantic_queries=cfg['num_semantic_queries'],
        num_instance_classes=cfg['num_instance_classes'],
        num_semantic_classes=cfg['num_semantic_classes'],
        num_layers=cfg['num_layers'],
        learned_query_feats=learned_query_feats,
        pc_range=cfg['pc_range'],
        voxel_range=cfg['voxel_range'],
        clamp_voxel_reference_points=cfg['clamp_voxel_reference_points'],
        perspective_embedding=dict(
            depth_num=cfg['depth_bins'],
            depth_start=cfg['depth_range'][0],
            depth_max=cfg['depth_range'][1],
            position_range=cfg['position_range'],
        ),
    )


def _built_head(fx: Fixture, dtype: torch.dtype) -> LaGSDualStreamTrackingHead:
    head = LaGSDualStreamTrackingHead(**_head_cfg(fx.sidecar)).eval()
    top = official_state(TOP_LEVEL_PREFIXES, seed=fx.seed, strip=False)
    state = convert_tracking_head(official_state(fx.prefixes, seed=fx.seed), top)
    head.load_state_dict(state, strict=True)
    return head.to(dtype)


def _run(fx: Fixture, dtype: torch.dtype) -> tuple[dict, dict, LaGSDualStreamTrackingHead, torch.Tensor]:
    head = _built_head(fx, dtype)
    volume = fx.input('voxel', dtype).permute(0, 1, 4, 3, 2)  # (z, y, x) -> our (x, y, z)
    trace: dict = {}
    with torch.no_grad():
        out = head(
            img_feats=fx.input('features', dtype),
            volume=volume,
            img2lidar=fx.input('tx_unproject_image_to_ego', dtype),
            img_shape=tuple(int(v) for v in fx.input('image_shape_hw', torch.int64)),
            keypoint_feats=fx.input('keypoint_features', dtype),
            keypoint_coords01=fx.input('keypoint_coords', dtype),
            inst_feats=fx.input('query_feats', dtype)[None],
            inst_pos=fx.input('query_embeds', dtype)[None],
            inst_ref01=fx.input('reference_points', dtype)[None],
            img_padding=tuple(int(v) for v in fx.input('image_padding_lrtb', torch.int64)),
            trace=trace,
        )
    return out, trace, head, volume


def _check_all(dtype: torch.dtype, rtol: float, atol: float, pe_atol: float) -> None:
    fx = Fixture(STAGE)
    out, trace, head, volume = _run(fx, dtype)
    checked = set()

    def check(name: str, tensor: torch.Tensor, atol_scale: float = atol) -> None:
        # Intermediates are stored rounded to float32 (FIXTURES.md): they cannot agree closer than that.
        key = f'output:{name}' if f'output:{name}' in fx.npz else f'output:{name}:subset_val'
        stored32 = fx.npz[key].dtype == np.float32
        fx.check(
            name, tensor, rtol=max(rtol, FLOAT32_STORAGE_RTOL) if stored32 else rtol, atol_scale=atol_scale
        )
        checked.add(name)

    check('input_proj', trace['input_proj'])
    check('image_pos', trace['image_pos'], pe_atol)
    check('keypoint_pos', trace['keypoint_pos'])
    for stream, other, base in (('semantic', 'instance', 0), ('instance', 'semantic', len(_OPS))):
        for k, (ours, official) in enumerate(_OPS):
            name = f'L0:op{base + k}_{stream}_' + official.format(stream=stream, other=other)
            check(name, trace[f'L0:{stream}:{ours}'])
    for layer in range(head.num_layers):
        check(f'semantic:layer{layer}_out', trace['semantic_layers'][:, layer])
        check(f'instance:layer{layer}_out', trace['instance_layers'][:, layer])
    to_zyx = (0, 1, 2, 5, 4, 3)
    check('semantic_cls_scores', out['sem_cls_logits'])
    check('semantic_mask_preds', head.mask_logits(out['sem_mask_embed'], volume).permute(to_zyx))
    check('instance_cls_scores', out['inst_cls_logits'])
    check('bbox_raw', out['box_code_raw'])
    check('new_reference_points', out['inst_ref_points'])
    check('bbox_preds', out['box_code'])
    check('instance_mask_preds', head.mask_logits(out['inst_mask_embed'], volume).permute(to_zyx))
    assert checked == set(fx.outputs()), (
        f'fixture outputs not compared: {sorted(set(fx.outputs()) - checked)}'
    )


def test_tracking_head_parity_float64() -> None:
    _check_all(torch.float64, rtol=1e-8, atol=1e-9, pe_atol=1e-9)


def test_tracking_head_parity_float32() -> None:
    _check_all(torch.float32, rtol=1e-5, atol=1e-5, pe_atol=5e-4)


def test_convert_rejects_unknown_key() -> None:
    from lags.release import ReleasedKeyError

    with pytest.raises(ReleasedKeyError, match='no_such_key'):
        convert_tracking_head({'no_such_key.weight': torch.zeros(1)}, {})


@pytest.mark.parametrize('experiment', sorted(EXPERIMENTS))
def test_tracking_head_param_count(experiment: str) -> None:
    manifest = load_manifest(experiment)
    _, dataset, stage = EXPERIMENTS[experiment]
    learned = stage == 'stage2'
    cfg = dict(num_instance_classes=10, num_semantic_classes=18) if dataset == 'nus' else {}
    if dataset == 'waymo':
        cfg = dict(num_instance_classes=3, num_semantic_classes=16)
    # Any box range: the parameter count does not depend on it.
    head = LaGSDualStreamTrackingHead(
        pc_range=(-1.0, -1.0, -1.0, 1.0, 1.0, 1.0), learned_query_feats=learned, **cfg
    )
    expected = block_param_count(manifest, 'tracking_head.') + sum(
        block_param_count(manifest, p) for p in TOP_LEVEL_PREFIXES
    )
    assert sum(p.numel() for p in head.parameters()) == expected
    # The released checkpoint loads strictly.
    top = official_state(TOP_LEVEL_PREFIXES, seed='A', manifest=manifest, strip=False)
    state = convert_tracking_head(official_state(['tracking_head.'], seed='A', manifest=manifest), top)
    head.load_state_dict(state, strict=True)
