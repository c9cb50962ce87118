"""SGEEncoder at test size: fine-only Gaussian heads, the raw coarse queries as the decoder's keypoints,
the persistent fine memory (bound, refill count, ages, the carried state), its losses and the paper
configs' encoder."""

from __future__ import annotations

import os.path as osp

import pytest
import torch
from mmdet3d.registry import MODELS
from mmengine.config import Config

from lags.models.encoders import SGEEncoder, SGEEncoderOutput
from lags.structures import NO_INSTANCE_ID, LaGSGaussianMemory
from tests.models.samples import batch_samples

from ._helpers import IMG_SHAPE, small_scene
from .test_latent_gaussian_encoder import CONFIGS, C, perturb_deformable_attention, small_cfg

BUDGET, MIN_FRESH = 64, 16
SGE_MODEL = osp.join(CONFIGS, 'sge', 'sge_v99_8xb1-12e_occ3d-nus-panoptic-f1p7.py')
SGE_WAYMO_MODEL = osp.join(CONFIGS, 'sge', 'sge_r50_8xb1-12e_occ3d-waymo-panoptic-f3p5.py')


def sge_cfg(**kw) -> dict:
    cfg = small_cfg(type_name='SGEEncoder')
    cfg.update(
        keypoint_feats='query',
        keypoint_coords='sampled',
        min_fresh=MIN_FRESH,
        ego_motion=dict(type='LaGSFeatureAwareEMC', motion_hidden_dims=8),
        # keep everything in range (the small grid) and cap at budget - min_fresh
        pruning=dict(
            type='LaGSGaussianPruning',
            keep_range=[-4.2, -4.2, -1.8, 4.2, 4.2, 1.8],
            min_confidence=None,
            min_opacity=None,
            max_kept=BUDGET - MIN_FRESH,
        ),
        confidence=dict(type='LaGSOpacityConfidence'),
    )
    cfg['streams']['fine']['num_points'] = BUDGET
    cfg.update(kw)
    return cfg


def build(**kw) -> SGEEncoder:
    torch.manual_seed(0)
    enc = MODELS.build(sge_cfg(**kw))
    perturb_deformable_attention(enc)
    return enc.eval()


def run(enc, memory=None, prev2cur=None, seed=0):
    pyramid, img_feats, lidar2img = small_scene(channels=C, seed=seed)
    gen = torch.Generator().manual_seed(seed)
    return enc(pyramid, img_feats, lidar2img, IMG_SHAPE, generator=gen, memory=memory, prev2cur=prev2cur)


def _shift(dx: float) -> torch.Tensor:
    pose = torch.eye(4, dtype=torch.float64)
    pose[0, 3] = dx
    return pose


def test_only_the_fine_stream_has_gaussian_heads_and_keypoints_are_the_raw_coarse_queries():
    enc = build()
    assert len(enc.heads) == 1 and enc.decode_streams == ('fine',)
    # the coarse stream keeps its sampler, projection and transformer ops
    assert len(enc.query_projs) == 2 and enc.transformer.stream_names == ('coarse', 'fine')
    assert not [k for k in enc.state_dict() if k.startswith('heads.1.')]
    with torch.no_grad():
        out = run(enc)
    assert isinstance(out, SGEEncoderOutput)
    g = out.gaussians
    assert g.stream_names == ['fine'] and g.stream_sizes == [BUDGET] and g.means.shape == (1, BUDGET, 3)
    coarse = enc.stream_names.index('coarse')
    assert out.coarse_feats is out.queries[coarse] and out.coarse_feats.shape == (1, 4, C)
    assert out.coarse_means is out.coords[coarse]
    assert out.voxel_feats.shape == (1, C, 16, 16, 4) and out.occupancy.shape == (1, 16, 16, 4)


def test_a_sequence_start_samples_the_whole_budget_fresh():
    enc = build()
    with torch.no_grad():
        out = run(enc)
    assert out.num_temporal == [0] and out.fresh_mask.shape == (1, BUDGET) and out.fresh_mask.all()
    (mem,) = out.memory
    assert isinstance(mem, LaGSGaussianMemory) and len(mem) == BUDGET
    assert (mem.age == 0).all() and (mem.ids == NO_INSTANCE_ID).all()
    assert not mem.query.requires_grad  # detached: the next frame starts without a graph
    torch.testing.assert_close(mem.means, out.gaussians.means[0])
    torch.testing.assert_close(mem.query, out.queries[enc.stream_names.index('fine')][0])
    # confidence updated once from 0: alpha * obs, zero outside the cameras' view
    assert (mem.confidence[~out.in_fov[0]] == 0).all() and (mem.confidence >= 0).all()


def test_memory_is_carried_pruned_refilled_and_bounded_over_frames():
    enc = build()
    out = run(enc)
    ages_seen = set()
    with torch.no_grad():
        for frame in range(1, 6):
            prev = out.memory[0]
            out = run(enc, memory=out.memory, prev2cur=_shift(0.2), seed=frame)
            (mem,) = out.memory
            kept = out.num_temporal[0]
            # pruned to at most budget - min_fresh, refilled to the budget
            assert 0 < kept <= BUDGET - MIN_FRESH
            assert int((~out.fresh_mask).sum()) == kept and int(out.fresh_mask.sum()) == BUDGET - kept
            assert len(mem) == BUDGET and out.gaussians.means.shape[1] == BUDGET
            # carried Gaussians are one frame older than in the previous memory; fresh ones are 0
            assert (mem.age[out.fresh_mask[0]] == 0).all()
            assert (mem.age[~out.fresh_mask[0]] >= 1).all()
            assert int(mem.age.max()) <= int(prev.age.max()) + 1
            ages_seen |= set(mem.age.tolist())
    assert max(ages_seen) >= 2


def test_a_frame_depends_on_the_memory_it_is_given():
    enc = build()
    with torch.no_grad():
        first = run(enc)
        with_memory = run(enc, memory=first.memory, prev2cur=_shift(0.0), seed=1)
        without = run(enc, memory=None, seed=1)
    assert with_memory.num_temporal == [BUDGET - MIN_FRESH] and without.num_temporal == [0]
    assert not torch.allclose(with_memory.voxel_feats, without.voxel_feats)


def test_a_memory_needs_its_pose_and_the_budget_split_is_checked():
    enc = build()
    with torch.no_grad():
        out = run(enc)
        with pytest.raises(ValueError, match='prev2cur'):
            run(enc, memory=out.memory)
    with pytest.raises(ValueError, match='max_kept=60 exceeds budget - min_fresh'):
        MODELS.build(sge_cfg(pruning=dict(type='LaGSGaussianPruning', max_kept=60)))
    with pytest.raises(ValueError, match="keypoint_feats='query'"):
        MODELS.build(sge_cfg(keypoint_feats='features'))


def test_losses_add_depth_and_fov_terms():
    enc = build(
        loss_gaussian_depth=dict(type='LaGSGaussianDepthLoss', loss_weight=1.0, depth_range=(0.1, 60.0)),
        loss_gaussian_fov=dict(type='LaGSGaussianFoVLoss', loss_weight=0.1),
    ).train()
    out = run(enc)
    gen = torch.Generator().manual_seed(0)
    labels = torch.randint(0, 18, (1, 16, 16, 4), generator=gen)
    mask = torch.rand(1, 16, 16, 4, generator=gen) > 0.3
    depth = torch.rand(1, 2, *IMG_SHAPE, generator=gen) * 5 + 0.5
    losses = enc.loss(out, batch_samples(gt_pano_sem=labels, mask_camera=mask, gt_depth=depth))
    assert set(losses) == {'loss_gaussian_sem', 'loss_voxel', 'loss_gaussian_depth', 'loss_gaussian_fov'}
    assert all(torch.isfinite(v) for v in losses.values())
    fresh_opacity = out.gaussians.opacities[out.fresh_mask]
    outside = (~out.in_fov[out.fresh_mask]).float()
    torch.testing.assert_close(losses['loss_gaussian_fov'], 0.1 * (fresh_opacity * outside).mean())
    sum(losses.values()).backward()


@pytest.mark.parametrize('path', [SGE_MODEL, SGE_WAYMO_MODEL], ids=osp.basename)
def test_the_paper_configs_build_the_released_sge_encoder(path):
    model = Config.fromfile(path).model.to_dict()
    cfg = dict(model['encoder'], grid=model['grid'])
    enc = MODELS.build(cfg)  # on the CPU (about 15 M parameters)
    assert isinstance(enc, SGEEncoder) and enc.budget == 8192 and enc.min_fresh == 2048
    assert enc.pruning.max_kept == 6144 and type(enc.ego_motion).__name__ == 'LaGSFeatureAwareEMC'
    assert sum(p.numel() for p in enc.ego_motion.parameters()) == 190_017
    assert enc.loss_gaussian_depth.loss_weight == 1.0 and enc.loss_gaussian_fov.loss_weight == 0.1
    waymo = 'waymo' in path
    assert enc.confidence.num_classes == (15 if waymo else 17)
    movable = enc.confidence.is_dynamic_class.nonzero().flatten().tolist()
    assert movable == ([1, 2, 4, 8, 9] if waymo else [2, 3, 4, 5, 6, 7, 9, 10])


def test_the_no_emc_and_no_confidence_ablations_run():
    """``LaGSIdentityEMC`` keeps the memory's centres; without ``confidence`` it stays 0."""
    enc = build(ego_motion=dict(type='LaGSIdentityEMC'), confidence=None)
    assert sum(p.numel() for p in enc.ego_motion.parameters()) == 0 and enc.confidence is None
    with torch.no_grad():
        first = run(enc)
        second = run(enc, memory=first.memory, prev2cur=_shift(5.0), seed=1)
    assert second.num_temporal == [BUDGET - MIN_FRESH]
    assert (first.memory[0].confidence == 0).all() and (second.memory[0].confidence == 0).all()
