"""``frozen=...`` of the LaGS detectors: frozen modules get no gradient and stay in eval mode; with
the whole single-frame model frozen, CTVIS clip training (``LaGSAssociationTracker``) trains only the
association head (the Table-I setting: one shared single-frame model)."""

from __future__ import annotations

import pytest
import torch
from mmengine.dataset import pseudo_collate

from lags.models.detectors import SINGLE_FRAME_MODULES

from ._smoke import build_smoke_model, frame_results, pack

CTVIS = dict(
    type='LaGSAssociationTracker',
    tracker=dict(type='LaGSCTVISAssociator'),
    data_preprocessor=dict(type='LaGSClipDataPreprocessor'),
    assoc_head=dict(type='CTVISEmbedHead', hidden_dims=16, out_dims=16),
    assoc_loss=dict(type='CTVISContrastiveLoss'),
)


def _clip(model, num_frames=2):
    frames = [
        pack(frame_results(model, t, ego_x=0.5 * t, timestamp=0.5 * t, start=t == 0))
        for t in range(num_frames)
    ]
    item = dict(inputs=dict(img=torch.stack([f[0] for f in frames])), data_samples=[f[1] for f in frames])
    return model.data_preprocessor(pseudo_collate([item]), training=True)


def test_ctvis_training_on_a_frozen_single_frame_model_trains_only_the_head():
    model = build_smoke_model(stage=1, frozen=SINGLE_FRAME_MODULES, **CTVIS)
    before = {k: v.clone() for k, v in model.state_dict().items() if not k.startswith('assoc_head.')}
    model.train()
    assert all(not getattr(model, name).training for name in SINGLE_FRAME_MODULES)
    assert model.assoc_head.training
    data = _clip(model)
    losses = model(data['inputs'], data['data_samples'], mode='loss')
    assert set(losses) == {'loss_assoc'}  # the frozen model's own losses train nothing
    losses['loss_assoc'].backward()
    assert all(p.grad is None for n, p in model.named_parameters() if not n.startswith('assoc_head.'))
    # the head is in the graph (one GT object per frame: no negatives, so its loss may be 0)
    assert losses['loss_assoc'].requires_grad
    assert all(p.grad is not None for p in model.assoc_head.parameters())
    # eval-mode forward: BatchNorm statistics of the frozen model did not move
    after = model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_unfrozen_ctvis_training_trains_everything_and_bad_names_are_refused():
    model = build_smoke_model(stage=1, **CTVIS)
    model.train()
    data = _clip(model)
    losses = model(data['inputs'], data['data_samples'], mode='loss')
    assert 'loss_assoc' in losses and 'loss_inst_mask' in losses
    with pytest.raises(ValueError, match="frozen names 'backbone', which is not a module"):
        build_smoke_model(stage=1, frozen=('backbone',))
