"""``LaGSAssociationTracker`` built from the smoke configs: the one Per-Frame baseline on the stage-2
weights (the single-frame merge, fresh ids every frame), and the input each training mode takes."""

from __future__ import annotations

import os.path as osp

import pytest
import torch
from mmdet3d.registry import MODELS
from mmengine.config import Config

from lags.models.detectors import LaGS, LaGSAssociationTracker

from ._smoke import CONFIGS, batch, build_smoke_model, frame_results, pack
from .test_frozen_modules import CTVIS, _clip

SMOKE_PERFRAME = osp.join(CONFIGS, 'lags-smoke_r18_1xb1-8e_synthetic-perframe.py')


@pytest.fixture(scope='module')
def models():
    """(the Per-Frame config's model, the stage-2 model), the same weights (the stage-2 model's)."""
    stage2 = build_smoke_model(stage=2, seed=3)
    perframe = MODELS.build(Config.fromfile(SMOKE_PERFRAME).model.to_dict())
    fit = perframe.load_state_dict(stage2.state_dict(), strict=False)
    # the config's load_from_partial.allow_unexpected: only the refiner is left out
    assert not fit.missing_keys and all(k.startswith('refiner.') for k in fit.unexpected_keys)
    assert Config.fromfile(SMOKE_PERFRAME).load_from_partial.allow_unexpected == ('refiner.',)
    return perframe.eval(), stage2.eval()


def test_per_frame_on_the_stage2_weights_is_the_single_frame_merge_with_fresh_ids(models):
    perframe, stage2 = models
    assert type(perframe) is LaGSAssociationTracker and perframe.tracker.next_id == 1
    perframe.panoptic_fusion_head.score_thr = 0.0  # random weights: let the merge keep instances
    seen: set[int] = set()
    for t in range(2):
        img, sample = pack(frame_results(perframe, t, ego_x=0.5 * t, timestamp=0.5 * t, start=t == 0))
        data = perframe.data_preprocessor(dict(inputs=dict(img=[img]), data_samples=[sample]), training=False)
        with torch.no_grad():
            torch.manual_seed(t)
            (out,) = perframe(data['inputs'], data['data_samples'], mode='predict')
            torch.manual_seed(t)
            frame = stage2.forward_frame(data['inputs']['imgs'], data['data_samples'])
            merged = perframe.panoptic_fusion_head(frame.decoder, frame.encoder.voxel_feats)[0]
        assert torch.equal(out.pred_pano_sem, merged['pano_sem'].cpu())
        # the same instances as the merge (ids = query + 1 there), each under a fresh track id
        ids = out.pred_track_instances.ids.tolist()
        assert ids and not set(ids) & seen and len(set(ids)) == len(ids)
        seen |= set(ids)
        inst, ref = out.pred_pano_inst, merged['pano_inst'].cpu()
        assert torch.equal(inst > 0, ref > 0)
        values = [ref[inst == tid].unique().tolist() for tid in ids]
        assert all(len(v) == 1 for v in values) and len({v[0] for v in values}) == len(ids)


def test_training_modes_take_their_input_and_name_the_fix():
    plain = build_smoke_model(
        stage=1, type='LaGSAssociationTracker', tracker=dict(type='LaGSMinVISAssociator')
    )
    plain.train()
    frames = batch(plain, seeds=(0,))
    assert torch.isfinite(plain(frames['inputs'], frames['data_samples'], mode='loss')['loss_inst_mask'])
    ctvis = build_smoke_model(stage=1, **CTVIS)
    ctvis.train()
    with pytest.raises(ValueError, match=r'LaGSAssociationTracker takes clips .* got single frames'):
        ctvis(frames['inputs'], frames['data_samples'], mode='loss')
    clip = _clip(ctvis)
    with pytest.raises(ValueError, match='LaGSAssociationTracker takes single frames'):
        plain(clip['inputs'], clip['data_samples'], mode='loss')
    assert isinstance(ctvis, LaGS) and 'loss_assoc' in ctvis(
        clip['inputs'], clip['data_samples'], mode='loss'
    )
    with pytest.raises(ValueError, match='assoc_head and assoc_loss go together'):
        build_smoke_model(stage=1, **dict(CTVIS, assoc_loss=None))
