"""The LaGS detector built from the smoke config: losses, gradients to every stage, predictions,
the metric, build-time checks and the grid frame handled by the data (``LaGSGridFrame``)."""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import pytest
import torch
from mmdet3d.registry import MODELS
from mmdet3d.structures import Det3DDataSample

from lags.evaluation.metrics import Occ4DPanopticMetric
from lags.models.decoders import LaGSPanopticFusionHead
from lags.models.encoders import EncoderOutput
from lags.structures import GridSpec

from ._smoke import CAR_CLASS, CAR_ID, batch, build_smoke_model, frame_results, pack, smoke_model_cfg


@pytest.fixture(scope='module')
def model():
    return build_smoke_model(stage=1)


def test_the_grid_reaches_every_stage_from_one_place(model):
    grid = model.grid
    assert isinstance(grid, GridSpec) and grid.shape == (40, 40, 8) and grid.frame == 'lidar'
    for part in (model.view_transformer, model.encoder, model.decoder, model.encoder.splatter):
        assert part.grid is grid
    assert isinstance(model.panoptic_fusion_head, LaGSPanopticFusionHead)
    assert model.panoptic_fusion_head.classes == model.decoder.classes


@pytest.mark.parametrize('with_object', [True, False])
def test_losses_finite_and_gradients_reach_every_stage(model, with_object):
    model.train()
    model.zero_grad()
    data = batch(model, with_object=with_object)
    assert data['inputs']['imgs'].shape == (2, 6, 3, 64, 128)  # 112 padded to pad_size_divisor 32
    losses = model(data['inputs'], data['data_samples'], mode='loss')
    for name in ('loss_depth', 'loss_gaussian_sem', 'loss_inst_mask', 'loss_sem_dice', 'd0.loss_inst_cls'):
        assert name in losses, name
    total = 0.0
    for name, value in losses.items():
        assert torch.isfinite(value).all(), name
        total = total + value
    assert total > 0
    total.backward()
    for part in ('img_backbone', 'img_neck', 'view_transformer', 'voxel_backbone', 'encoder', 'decoder'):
        grads = [p.grad for n, p in model.named_parameters() if n.startswith(part) and p.grad is not None]
        assert grads and any(g.abs().sum() > 0 for g in grads), f'no gradient reaches {part}'


def test_a_clip_is_refused_with_the_model_type_that_takes_it(model):
    model.train()
    data = batch(model, seeds=(0,))
    clip = data['inputs']['imgs'][:, None]  # (B, T=1, N, 3, H, W)
    with pytest.raises(ValueError, match="LaGS takes single frames.*model.type='LaGSTracking'"):
        model(dict(imgs=clip), [data['data_samples']], mode='loss')
    with pytest.raises(ValueError, match='LaGS takes single frames'):
        model(dict(imgs=clip), data['data_samples'], mode='predict')


def test_the_criterion_assigns_the_car_and_nothing_else(model):
    model.train()
    data = batch(model, seeds=(0,))
    out = model.forward_frame(data['inputs']['imgs'], data['data_samples'])
    _, assigned = model.frame_losses(out, data['data_samples'])
    assert isinstance(out.encoder, EncoderOutput)
    assert assigned[0].shape == (60,) and sorted(assigned[0].unique().tolist()) == [0, CAR_ID]
    assert int((assigned[0] == CAR_ID).sum()) == 1


def test_predict_fills_panoptic_fields_that_the_metric_scores(model):
    model.eval()
    data = batch(model, training=False)
    with torch.no_grad():
        out = model(data['inputs'], data['data_samples'], mode='predict')
    assert len(out) == 2
    for sample in out:
        assert tuple(sample.pred_pano_sem.shape) == (40, 40, 8) == tuple(sample.pred_pano_inst.shape)
        assert int(sample.pred_pano_sem.min()) >= 0 and int(sample.pred_pano_sem.max()) <= 17
        things = (sample.pred_pano_sem >= 1) & (sample.pred_pano_sem <= 10)
        assert not (sample.pred_pano_inst[~things] != 0).any()  # ids only on thing voxels
    metric = Occ4DPanopticMetric()
    metric.dataset_meta = dict(classes=tuple(f'c{i}' for i in range(18)))
    metric.process({}, [s.to_dict() for s in out])
    result = metric.compute_metrics(metric.results)
    assert 0.0 <= result['mIoU'] <= 100.0 and 0.0 <= result['IoU'] <= 100.0


def test_predict_equals_the_fusion_head_on_the_decoder_outputs(model):
    """The detector adds nothing to the merge: its output is the fusion head's."""
    model.eval()
    data = batch(model, seeds=(3,), training=False)
    with torch.no_grad():
        torch.manual_seed(1)
        out = model.forward_frame(data['inputs']['imgs'], data['data_samples'])
        expected = model.panoptic_fusion_head(out.decoder, out.encoder.voxel_feats)[0]
        torch.manual_seed(1)
        sample = model(data['inputs'], data['data_samples'], mode='predict')[0]
    assert torch.equal(sample.pred_pano_sem, expected['pano_sem'])
    assert torch.equal(sample.pred_pano_inst, expected['pano_inst'])
    # a single-frame model's tracks: the merge's kept instance queries, ids = query index + 1
    tracks = sample.pred_track_instances
    assert torch.equal(tracks.ids, expected['inst_query_idx'].cpu() + 1)
    assert torch.equal(tracks.labels, expected['inst_labels'].cpu())
    assert torch.equal(tracks.boxes, expected['inst_boxes'].cpu())
    assert set(sample.pred_pano_inst.unique().tolist()) - {0} <= set(tracks.ids.tolist())


def test_missing_geometry_is_named(model):
    data = batch(model, seeds=(0,), training=False)
    meta = dict(data['data_samples'][0].metainfo)
    meta.pop('img2grid')  # the lifting's image -> grid matrix (LaGSGridFrame)
    with pytest.raises(KeyError, match='img2grid'):
        model(data['inputs'], [Det3DDataSample(metainfo=meta)], mode='predict')


def test_data_in_another_grid_frame_is_refused(model):
    img, sample = pack(frame_results(model, 0), frame='ego')
    data = model.data_preprocessor(dict(inputs=dict(img=[img]), data_samples=[sample]), training=False)
    with pytest.raises(ValueError, match="grid frame 'ego'.*model.grid.frame is 'lidar'"):
        model(data['inputs'], data['data_samples'], mode='predict')


def test_encoder_decoder_coupling_is_checked_when_the_model_is_built():
    cfg = smoke_model_cfg(stage=1)
    single = copy.deepcopy(cfg)
    single['encoder']['streams'].pop('coarse')
    single['encoder']['coarse_stream'] = None  # the one-stream encoder (lags_v99.py fine_only_encoder)
    with pytest.raises(ValueError, match='with_gaussian_attn=True.*provides no coarse Gaussians'):
        MODELS.build(single)
    single['decoder']['with_gaussian_attn'] = False
    model = MODELS.build(single)
    assert model.encoder.coarse_stream is None and model.encoder.transformer.stream_names == ('fine',)
    two = copy.deepcopy(cfg)
    two['decoder']['with_gaussian_attn'] = False
    with pytest.raises(ValueError, match='with_gaussian_attn=False.*provides coarse Gaussians'):
        MODELS.build(two)


def test_a_conflicting_shared_value_is_an_error():
    cfg = smoke_model_cfg(stage=1)
    cfg['decoder']['grid'] = dict(range=[-8, -8, -1, 8, 8, 5.4], voxel_size=[0.8, 0.8, 0.8])
    with pytest.raises(ValueError, match='TrackOccDecoder: grid=.*conflicts with the shared value'):
        MODELS.build(cfg)


def _rotation_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_ego_grid_frame_equals_lidar_frame_of_the_same_geometry(model):
    """A grid in the ego frame (Occ3D-nuScenes) gives what the LiDAR-frame grid gives for the same
    cameras and boxes relative to the grid: LaGSGridFrame moves cameras and boxes by lidar2ego."""
    model.eval()
    lidar2ego = np.eye(4)
    lidar2ego[:3, :3] = _rotation_z(math.pi / 2)  # nuScenes' LiDAR sits ~90 deg turned, 1.8 m up
    lidar2ego[:3, 3] = [0.9, 0.1, 1.8]
    lidar = frame_results(model, 3)
    ego = copy.deepcopy(lidar)
    # The same cameras relative to the grid: lidar2cam(ego sample) @ inv(lidar2ego) == lidar2cam(lidar).
    ego['lidar2cam'] = lidar['lidar2cam'] @ lidar2ego
    ego['lidar2img'] = lidar['cam2img'] @ ego['lidar2cam']
    ego['lidar2ego'] = lidar2ego
    boxes = lidar['gt_bboxes_3d'].clone()
    boxes.translate(torch.from_numpy(-lidar2ego[:3, 3]).float())
    boxes.rotate(torch.from_numpy(lidar2ego[:3, :3]).float())  # inverse rotation (points @ R)
    ego['gt_bboxes_3d'] = boxes
    outs = {}
    for frame, results in (('lidar', lidar), ('ego', ego)):
        img, sample = pack(results, frame)
        model.grid = dataclasses.replace(model.grid, frame=frame)
        data = model.data_preprocessor(dict(inputs=dict(img=[img]), data_samples=[sample]), training=False)
        torch.manual_seed(0)
        with torch.no_grad():
            outs[frame] = (model.forward_frame(data['inputs']['imgs'], data['data_samples']), sample)
    model.grid = dataclasses.replace(model.grid, frame='lidar')
    (a, sample_a), (b, sample_b) = outs['lidar'], outs['ego']
    torch.testing.assert_close(b.encoder.voxel_feats, a.encoder.voxel_feats, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(
        b.decoder['layers'][-1]['inst_cls_logits'],
        a.decoder['layers'][-1]['inst_cls_logits'],
        atol=1e-4,
        rtol=1e-4,
    )
    box_a, box_b = sample_a.gt_instances_3d.bboxes_3d.tensor, sample_b.gt_instances_3d.bboxes_3d.tensor
    torch.testing.assert_close(box_b, box_a, atol=1e-5, rtol=1e-5)
    assert int(sample_b.gt_instances_3d.labels_3d[0]) == CAR_CLASS
