"""``LaGSAssociationTracker``: the single-frame merge, then the associator's ``track`` (stubbed
model); the CTVIS clip loss (stubbed frames)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch
from mmdet3d.registry import MODELS
from mmdet3d.structures import Det3DDataSample

from lags.models.detectors import LaGSAssociationTracker

from ._scenes import CAR, GRID, SHAPE, box_mask


class _StubModel:
    """Decodes two queries: query 1 (id 2 in the merge) is a car moving +1 voxel per frame."""

    def __init__(self, tracker):
        self.tracker = tracker
        self.assoc_head = None  # MinVIS: the decoded queries themselves
        self.t = 0

    def forward_frame(self, imgs, samples):
        queries = torch.zeros(1, 2, 4)
        queries[0, 1, 1] = 1.0
        return SimpleNamespace(decoder=dict(inst_queries=queries), encoder=SimpleNamespace(voxel_feats=None))

    def panoptic_fusion_head(self, decoded, volume):
        inst = np.zeros(SHAPE, np.int64)
        sem = np.full(SHAPE, 17)
        m = box_mask(2 + self.t, 5 + self.t, 3, 6)
        inst[m], sem[m] = 2, CAR
        self.t += 1
        # the merge's kept instance queries: query 1, with its score, dataset class and box
        kept = dict(
            inst_query_idx=torch.tensor([1]),
            inst_scores=torch.tensor([0.9]),
            inst_labels=torch.tensor([CAR]),
            inst_boxes=torch.zeros(1, 9),
        )
        return [dict(pano_sem=torch.as_tensor(sem), pano_inst=torch.as_tensor(inst), **kept)]


def sample(start: bool) -> Det3DDataSample:
    return Det3DDataSample(metainfo=dict(grid2global=np.eye(4), sequence_start=start, timestamp=0.0))


@pytest.mark.parametrize('name', ['LaGSLCAAssociator', 'LaGSMinVISAssociator', 'LaGSAB3DMOTAssociator'])
def test_predict_associated_gives_track_ids_to_the_merged_instances(name):
    model = _StubModel(MODELS.build(dict(type=name, grid=GRID)))
    ids = []
    for t in range(3):
        (result,), _ = LaGSAssociationTracker.predict_frame(model, torch.zeros(1), [sample(t == 0)])
        values = np.unique(result['pano_inst'].numpy())
        assert len(values) == 2 and values[0] == 0  # background and one instance
        ids.append(int(values[1]))
        # the track table lists the painted track, with the merge's class and score
        tracks = result['tracks']
        assert tracks.ids.tolist() == [ids[-1]] and tracks.labels.tolist() == [CAR]
        assert tracks.scores.tolist() == pytest.approx([0.9]) and tracks.boxes.shape == (1, 9)
    assert len(set(ids)) == 1


def test_predict_associated_needs_batch_one():
    model = _StubModel(MODELS.build(dict(type='LaGSLCAAssociator', grid=GRID)))
    with pytest.raises(ValueError, match='one frame at a time'):
        LaGSAssociationTracker.predict_frame(model, torch.zeros(2), [sample(True), sample(False)])


class _ClipStub:
    """Two frames of two queries; query q of frame t is assigned GT id ``ASSIGNED[t][q]``."""

    ASSIGNED = [[1, 2], [2, -1]]
    single_frame_frozen = False  # the single-frame losses are trained (and reported) too

    def __init__(self):
        from lags.models.losses.ctvis_contrastive_loss import CTVISContrastiveLoss

        self.assoc_head = torch.nn.Identity()
        self.assoc_loss = CTVISContrastiveLoss()
        self.queries = [torch.tensor([[1.0, 0.0], [0.0, 1.0]]), torch.tensor([[0.0, 2.0], [5.0, 5.0]])]
        self.t = 0

    def forward_frame(self, imgs, samples):
        out = SimpleNamespace(decoder=dict(inst_queries=self.queries[self.t][None]))
        self.t += 1
        return out

    def frame_losses(self, out, samples):
        from lags.structures import NO_GT

        ids = torch.tensor([NO_GT if i < 0 else i for i in self.ASSIGNED[self.t - 1]])
        return dict(loss_x=torch.tensor(1.0)), [ids]


def test_ctvis_clip_loss_contrasts_each_frame_with_the_others():
    import math

    losses = LaGSAssociationTracker.contrastive_loss(_ClipStub(), torch.zeros(1, 2), [[object(), object()]])
    assert losses['loss_x'].item() == pytest.approx(1.0)  # averaged over the frames
    # frame 0 anchors (ids 1, 2) vs frame 1 key (0, 2) id 2: anchor id 1 has no positive; anchor
    # id 2 = (0, 1) has k+ = (0, 2) (dot 2) and no negative -> no usable anchor, loss 0.
    # frame 1 anchor id 2 = (0, 2) vs keys (1, 0) id 1 (dot 0), (0, 1) id 2 (dot 2): log(1 + e^-2).
    assert losses['loss_assoc'].item() == pytest.approx((0.0 + math.log(1 + math.exp(-2.0))) / 2, rel=1e-6)


def test_per_frame_gives_the_merged_instance_a_fresh_id_every_frame():
    model = _StubModel(MODELS.build(dict(type='LaGSPerFrameAssociator', grid=GRID)))
    ids = []
    for t in range(3):
        (result,), _ = LaGSAssociationTracker.predict_frame(model, torch.zeros(1), [sample(t == 0)])
        ids += result['tracks'].ids.tolist()
        assert set(np.unique(result['pano_inst'].numpy()).tolist()) == {0, ids[-1]}
    assert ids == [1, 2, 3]  # never repeated, not even across the sequence start
