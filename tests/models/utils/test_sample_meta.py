"""``lags.models.utils.sample_meta``: the metainfo and GT-box readers of the models, on hand cases."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from mmdet3d.structures import Det3DDataSample, LiDARInstance3DBoxes
from mmengine.structures import InstanceData

from lags.models.utils.sample_meta import (
    gravity_centre_boxes,
    grid_boxes,
    grid_pose,
    meta,
    sequence_start,
    stack_meta,
    timestamp,
)


def _sample(**metainfo) -> Det3DDataSample:
    sample = Det3DDataSample()
    sample.set_metainfo(metainfo)
    return sample


def test_meta_reads_a_key_and_names_a_missing_one_with_its_batch_index():
    sample = _sample(timestamp=1.5)
    assert meta(sample, 'timestamp') == 1.5
    with pytest.raises(KeyError, match=r"data sample 3 has no metainfo 'grid2img'.*\['timestamp'\]"):
        meta(sample, 'grid2img', 3)


def test_stack_meta_stacks_per_sample_matrices_as_float32():
    a, b = np.eye(4)[None].repeat(2, 0), 2 * np.eye(4)[None].repeat(2, 0)
    out = stack_meta([_sample(grid2img=a), _sample(grid2img=b)], 'grid2img', torch.device('cpu'))
    assert out.shape == (2, 2, 4, 4) and out.dtype == torch.float32
    torch.testing.assert_close(out[1], torch.as_tensor(b, dtype=torch.float32))
    with pytest.raises(KeyError, match='data sample 1'):
        stack_meta([_sample(grid2img=a), _sample()], 'grid2img', torch.device('cpu'))


def test_grid_pose_timestamp_and_sequence_start():
    pose = np.eye(4)
    pose[:3, 3] = (600.25, 1600.125, 1.0)  # a global position whose float32 rounding would show
    sample = _sample(grid2global=pose, timestamp=np.float64(12.25), sequence_start=np.bool_(True))
    out = grid_pose(sample)
    assert out.dtype == torch.float64
    np.testing.assert_array_equal(out.numpy(), pose)
    assert timestamp(sample) == 12.25 and isinstance(timestamp(sample), float)
    assert sequence_start(sample) is True
    with pytest.raises(KeyError, match='LaGSGridFrame'):
        grid_pose(_sample())


def test_gravity_centre_boxes_lifts_the_bottom_centre_by_half_the_height():
    # mmdet3d boxes: [x, y, z_bottom, l, w, h, yaw, vx, vy]
    raw = torch.tensor([[1.0, 2.0, -1.0, 4.0, 2.0, 1.6, 0.3, 0.5, -0.25]])
    boxes = LiDARInstance3DBoxes(raw, box_dim=9)
    out = gravity_centre_boxes(boxes)
    expected = raw.clone()
    expected[0, 2] = -1.0 + 0.8
    torch.testing.assert_close(out, expected)
    # a plain tensor is taken as gravity-centred already
    assert gravity_centre_boxes(raw) is raw
    with pytest.raises(ValueError, match='box_dim 9'):
        gravity_centre_boxes(LiDARInstance3DBoxes(raw[:, :7], box_dim=7))
    sample = Det3DDataSample()
    sample.gt_instances_3d = InstanceData(bboxes_3d=boxes)
    torch.testing.assert_close(grid_boxes(sample), expected)
