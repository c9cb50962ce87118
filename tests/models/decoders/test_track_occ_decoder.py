"""TrackOccDecoder: build from config, shapes per layer, gradients, track queries."""

from __future__ import annotations

import pytest
import torch
from mmdet3d.registry import MODELS

from lags.models.decoders import LaGSPanopticFusionHead
from lags.structures import GridSpec

from .conftest import (
    GRID,
    as_sample,
    empty_gt,
    make_lidar2img,
    paper_criterion_cfg,
    scene_gt,
    tiny_decoder_cfg,
)

B, N, C = 2, 2, 32


def _inputs(requires_grad=False, chans=C):
    torch.manual_seed(0)
    volume = torch.randn(B, chans, *GRID, requires_grad=requires_grad)
    feats = [torch.randn(B, N, chans, 4, 6, requires_grad=requires_grad)]
    gauss = torch.randn(B, 5, chans, requires_grad=requires_grad)
    means = torch.rand(B, 5, 3) * torch.tensor([80.0, 80.0, 6.4]) + torch.tensor([-40.0, -40.0, -1.0])
    return dict(
        volume=volume,
        img_feats=feats,
        lidar2img=make_lidar2img(B, N),
        img_shape=(32, 48),
        gauss_feats=gauss,
        gauss_means=means,
    )


def _build(**kw):
    dec = MODELS.build(tiny_decoder_cfg(**kw))
    dec.init_weights()
    return dec


def test_shapes_of_every_layer_and_gradients_reach_inputs():
    dec = _build()
    inp = _inputs(requires_grad=True)
    out = dec(**inp)
    assert len(out['layers']) == 2
    for layer in out['layers']:
        assert layer['inst_cls_logits'].shape == (B, 6, 10)
        assert layer['inst_mask_embed'].shape == (B, 6, C)
        assert layer['inst_boxes'].shape == (B, 6, 10)
        assert layer['sem_cls_logits'].shape == (B, 4, 7)
        assert layer['sem_mask_embed'].shape == (B, 4, C)
        centre = layer['inst_boxes'][..., :3]
        lo, hi = torch.tensor(dec.grid.min), torch.tensor(dec.grid.max)
        assert (centre >= lo).all() and (centre <= hi).all()
    assert out['inst_queries'].shape == (B, 6, C) and out['inst_ref_points'].shape == (B, 6, 3)
    losses = dec.loss(out, inp['volume'], [as_sample(scene_gt()), as_sample(empty_gt())]).losses
    assert len(losses) == 14 and all(torch.isfinite(v) for v in losses.values())
    sum(losses.values()).backward()
    for name in ('volume', 'gauss_feats'):
        assert inp[name].grad is not None and inp[name].grad.abs().sum() > 0, name
    assert inp['img_feats'][0].grad.abs().sum() > 0


def test_reference_points_are_refined_by_the_box_centres():
    dec = _build()
    out = dec(**_inputs())
    first = out['layers'][0]
    torch.testing.assert_close(dec.grid.denormalise(first['inst_centre01']), first['inst_boxes'][..., :3])
    torch.testing.assert_close(out['inst_ref_points'], out['layers'][-1]['inst_centre01'])


def test_track_queries_are_prepended_detection_queries():
    dec = _build()
    dec.eval()
    inp = _inputs()
    tracks = torch.randn(B, 3, C)
    refs = torch.rand(B, 3, 3)
    out = dec(**inp, track_queries=tracks, track_ref_points=refs)
    assert out['num_track_queries'] == 3
    assert out['layers'][0]['inst_cls_logits'].shape == (B, 9, 10)
    # The track slots depend on the track features, the learned queries see them only through attention.
    out2 = dec(**inp, track_queries=tracks + 1.0, track_ref_points=refs)
    assert not torch.allclose(
        out['layers'][0]['inst_mask_embed'][:, :3], out2['layers'][0]['inst_mask_embed'][:, :3]
    )
    with pytest.raises(ValueError, match='track_ref_points'):
        dec(**inp, track_queries=tracks)


def test_without_gaussians_and_shared_layers():
    dec = _build(with_gaussian_attn=False, share_stream_layers=True)
    inp = _inputs()
    inp.pop('gauss_feats'), inp.pop('gauss_means')
    out = dec(**inp)
    assert out['layers'][-1]['sem_mask_embed'].shape == (B, 4, C)
    n_shared = sum(p.numel() for p in dec.parameters())
    n_separate = sum(p.numel() for p in _build(with_gaussian_attn=False).parameters())
    n_layer = sum(p.numel() for p in dec.inst_layers.parameters())
    assert n_separate - n_shared == n_layer
    with pytest.raises(ValueError, match='needs gauss_feats'):
        _build()(**inp)


def test_bad_inputs_raise():
    dec = _build()
    inp = _inputs()
    with pytest.raises(ValueError, match='image feature levels'):
        dec(**{**inp, 'img_feats': inp['img_feats'] * 2})
    with pytest.raises(ValueError, match='volume must be'):
        dec(**{**inp, 'volume': torch.zeros(B, 16, *GRID)})
    with pytest.raises(ValueError, match='GridSpec: range'):
        _build(grid=dict(range=(0, 0, 0, -1, 1, 1), voxel_size=(1, 1, 1)))
    with pytest.raises(TypeError, match="missing .*'criterion'"):
        MODELS.build({k: v for k, v in tiny_decoder_cfg().items() if k != 'criterion'})


def test_mask_logits_is_the_per_voxel_dot_product():
    embed, volume = torch.randn(2, 3, 5), torch.randn(2, 5, 4, 3, 2)
    logits = MODELS.get('TrackOccDecoder').mask_logits(embed, volume)
    assert logits.shape == (2, 3, 4, 3, 2)
    torch.testing.assert_close(logits[1, 2, 3, 0, 1], embed[1, 2] @ volume[1, :, 3, 0, 1])


@pytest.mark.full_size
def test_paper_size_forward_on_cpu():
    paper_grid = GridSpec((-40.0, -40.0, -1.0, 40.0, 40.0, 5.4), (0.4, 0.4, 0.4))
    # 500 + 100 queries, 4 layers, C 256 (the module defaults are the paper's)
    dec = MODELS.build(dict(type='TrackOccDecoder', grid=paper_grid, criterion=paper_criterion_cfg()))
    dec.init_weights()
    dec.eval()
    torch.manual_seed(0)
    inp = dict(
        volume=torch.randn(1, 256, 200, 200, 16),
        img_feats=[torch.randn(1, 6, 256, 20, 50)],
        lidar2img=make_lidar2img(1, 6, focal=400.0, cx=400.0, cy=160.0),
        img_shape=(320, 800),
        gauss_feats=torch.randn(1, 512, 256),
        gauss_means=torch.rand(1, 512, 3) * 60 - 30,
    )
    with torch.no_grad():
        out = dec(**inp)
        res = LaGSPanopticFusionHead(dec.thing_classes, dec.stuff_classes, dec.free_label)(out, inp['volume'])
    assert len(out['layers']) == 4
    assert out['layers'][-1]['inst_cls_logits'].shape == (1, 500, 10)
    assert out['layers'][-1]['sem_mask_embed'].shape == (1, 100, 256)
    assert res[0]['pano_sem'].shape == (200, 200, 16)


def test_decoder_layer_reads_every_source():
    torch.manual_seed(0)
    layer = MODELS.build(
        dict(
            type='TrackOccDecoderLayer',
            embed_dims=16,
            num_heads=2,
            ffn_dims=32,
            deform_heads=2,
            deform_points=2,
        )
    ).eval()
    args = dict(
        query=torch.randn(1, 3, 16),
        query_pos=torch.randn(1, 3, 16),
        reference_points=torch.rand(1, 3, 3),
        other=torch.randn(1, 2, 16),
        other_pos=torch.randn(1, 2, 16),
        img_tokens=torch.randn(1, 7, 16),
        img_pos=torch.randn(1, 7, 16),
        volume=torch.randn(1, 16, 4, 4, 2),
        gauss_feats=torch.randn(1, 5, 16),
        gauss_pos=torch.randn(1, 5, 16),
    )
    out = layer(**args)
    assert out.shape == (1, 3, 16)
    for name in ('other', 'img_tokens', 'volume', 'gauss_feats', 'img_pos', 'gauss_pos'):
        # a random change (adding the same vector to every key would leave the softmax unchanged)
        changed = layer(**{**args, name: args[name] + torch.randn_like(args[name])})
        assert (changed - out).abs().max() > 1e-4, name
    with pytest.raises(ValueError, match='with_gaussian_attn'):
        layer(**{**args, 'gauss_feats': None})
