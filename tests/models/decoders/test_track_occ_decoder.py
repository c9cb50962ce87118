"""TrackOccDecoder (the released dual-stream head behind the detector's interface): build from config,
shapes per layer, gradients, frames of the reference points, track queries, bad inputs."""

from __future__ import annotations

import pytest
import torch
from mmdet3d.registry import MODELS

from lags.models.decoders import LaGSPanopticFusionHead
from lags.structures import GridSpec

from .conftest import (
    BOX_RANGE,
    GRID,
    as_sample,
    empty_gt,
    make_lidar2img,
    paper_criterion_cfg,
    scene_gt,
    tiny_decoder_cfg,
)

B, N, C = 2, 2, 32


def _inputs(requires_grad=False, chans=C, bsz=B):
    torch.manual_seed(0)
    volume = torch.randn(bsz, chans, *GRID, requires_grad=requires_grad)
    feats = [torch.randn(bsz, N, chans, 4, 6, requires_grad=requires_grad)]
    gauss = torch.randn(bsz, 5, chans, requires_grad=requires_grad)
    means = torch.rand(bsz, 5, 3) * torch.tensor([80.0, 80.0, 6.4]) + torch.tensor([-40.0, -40.0, -1.0])
    return dict(
        volume=volume,
        img_feats=feats,
        lidar2img=make_lidar2img(bsz, N),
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
    assert len(out['layers']) == 2 and out['num_track_queries'] == 0
    for layer in out['layers']:
        assert layer['inst_cls_logits'].shape == (B, 6, 10)
        assert layer['inst_mask_embed'].shape == (B, 6, C)
        assert layer['inst_boxes'].shape == (B, 6, 10)
        assert layer['inst_centre01'].shape == (B, 6, 3)
        assert layer['sem_cls_logits'].shape == (B, 4, 7)  # semantic_classes default: the stuff classes
        assert layer['sem_mask_embed'].shape == (B, 4, C)
    assert out['inst_queries'].shape == (B, 6, C) and out['inst_ref_points'].shape == (B, 6, 3)
    assert not out['inst_ref_points'].requires_grad
    losses = dec.loss(out, [as_sample(scene_gt()), as_sample(empty_gt())]).losses
    assert len(losses) == 14 and all(torch.isfinite(v) for v in losses.values())
    sum(losses.values()).backward()
    for name in ('volume', 'gauss_feats'):
        assert inp[name].grad is not None and inp[name].grad.abs().sum() > 0, name
    assert inp['img_feats'][0].grad.abs().sum() > 0


def test_every_parameter_is_the_released_heads():
    dec = _build(semantic_classes=tuple(range(18)), learned_query_feats=False)
    assert dec.semantic_classes == tuple(range(18))
    names = [n for n, _ in dec.named_parameters()]
    assert names and all(n.startswith('head.') for n in names)
    assert dec.head.inst_content is None and dec.head.pc_range == BOX_RANGE
    assert dec.head.voxel_range == tuple(dec.grid.range)
    assert dec(**_inputs())['layers'][-1]['sem_cls_logits'].shape == (B, 4, 18)
    learned = _build(learned_query_feats=True)
    extra = {n for n, _ in learned.named_parameters()} - set(names)
    assert extra == {'head.inst_content.weight'}


def test_reference_points_are_the_refined_box_centres_over_the_grid():
    dec = _build()
    out = dec(**_inputs())
    for layer in out['layers']:
        torch.testing.assert_close(dec.grid.normalise(layer['inst_boxes'][..., :3]), layer['inst_centre01'])
    torch.testing.assert_close(out['inst_ref_points'], out['layers'][-1]['inst_centre01'])


def test_query_pos_is_the_heads_embedding_of_grid_reference_points():
    dec = _build().eval()
    _, pos, ref_pc = dec.head.initial_instance_queries()
    ref_grid = dec.grid.normalise(dec.head.box_coder.denormalise(ref_pc))
    torch.testing.assert_close(dec.query_pos(ref_grid), pos)


def test_track_queries_are_prepended_to_the_instance_queries():
    dec = _build().eval()
    inp = _inputs()
    tracks = torch.randn(B, 3, C)
    refs = torch.rand(B, 3, 3)
    out = dec(**inp, track_queries=tracks, track_ref_points=refs)
    assert out['num_track_queries'] == 3
    assert out['layers'][0]['inst_cls_logits'].shape == (B, 9, 10)
    assert out['inst_ref_points'].shape == (B, 9, 3)
    out2 = dec(**inp, track_queries=tracks + 1.0, track_ref_points=refs)
    assert not torch.allclose(
        out['layers'][0]['inst_mask_embed'][:, :3], out2['layers'][0]['inst_mask_embed'][:, :3]
    )
    with pytest.raises(ValueError, match='track_ref_points'):
        dec(**inp, track_queries=tracks)


def test_a_track_query_copying_a_learned_query_decodes_like_it():
    """A track query with a learned query's feature and (grid-frame) reference point is that query
    again: the grid -> box-range conversion and the positional embedding of tracks are the head's."""
    dec = _build(learned_query_feats=False).eval()
    feats, _, ref_pc = dec.head.initial_instance_queries()
    ref_grid = dec.grid.normalise(dec.head.box_coder.denormalise(ref_pc))
    copy = [4, 1]
    inp = _inputs(bsz=1)
    with torch.no_grad():
        out = dec(**inp, track_queries=feats[None, copy], track_ref_points=ref_grid[None, copy])
    for key in ('inst_cls_logits', 'inst_boxes', 'inst_mask_embed'):
        layer = out['layers'][-1][key]
        torch.testing.assert_close(layer[:, :2], layer[:, [2 + i for i in copy]], msg=key)


def test_without_gaussians():
    dec = _build(with_gaussian_attn=False)
    assert dec.head.keypoint_pos_mlp is None and dec.head.inst_layers[0].gauss_attn is None
    inp = _inputs()
    inp.pop('gauss_feats'), inp.pop('gauss_means')
    out = dec(**inp)
    assert out['layers'][-1]['sem_mask_embed'].shape == (B, 4, C)
    with pytest.raises(ValueError, match='coarse Gaussians'):
        _build()(**inp)


def test_bad_inputs_raise():
    dec = _build()
    inp = _inputs()
    with pytest.raises(ValueError, match='image feature levels'):
        dec(**{**inp, 'img_feats': inp['img_feats'] * 2})
    with pytest.raises(ValueError, match='volume must be'):
        dec(**{**inp, 'volume': torch.zeros(B, 16, *GRID)})
    with pytest.raises(ValueError, match='lidar2img batch'):
        dec(**{**inp, 'lidar2img': inp['lidar2img'][:1]})
    with pytest.raises(ValueError, match='GridSpec: range'):
        _build(grid=dict(range=(0, 0, 0, -1, 1, 1), voxel_size=(1, 1, 1)))
    with pytest.raises(ValueError, match='image_level 1 is not one of the 1'):
        _build(image_level=1)
    with pytest.raises(ValueError, match='needs box_range.*model.box_range'):
        _build(box_range=None)
    with pytest.raises(TypeError, match="missing .*'criterion'"):
        MODELS.build({k: v for k, v in tiny_decoder_cfg().items() if k != 'criterion'})


def test_the_configured_image_level_is_read():
    dec = _build(num_feature_levels=2, image_level=1).eval()
    inp = _inputs()
    other = torch.randn_like(inp['img_feats'][0])
    with torch.no_grad():
        base = dec(**{**inp, 'img_feats': [other, inp['img_feats'][0]]})
        same = dec(**{**inp, 'img_feats': [other * 3.0, inp['img_feats'][0]]})
        diff = dec(**{**inp, 'img_feats': [other, inp['img_feats'][0] * 3.0]})
    torch.testing.assert_close(same['inst_queries'], base['inst_queries'])
    assert not torch.allclose(diff['inst_queries'], base['inst_queries'])


@pytest.mark.full_size
def test_paper_size_forward_on_cpu():
    paper_grid = GridSpec((-40.0, -40.0, -1.0, 40.0, 40.0, 5.4), (0.4, 0.4, 0.4))
    # 500 + 100 queries, 4 layers, C 256 (the module defaults are the release's)
    dec = MODELS.build(
        dict(type='TrackOccDecoder', grid=paper_grid, box_range=BOX_RANGE, criterion=paper_criterion_cfg())
    )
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
