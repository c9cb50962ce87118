"""LaGSDropInstancesWithoutOccupancy: the release's DropLabelsWithoutOccupancy(mask=camera)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from mmdet3d.registry import TRANSFORMS
from mmdet3d.structures import LiDARInstance3DBoxes
from mmengine.registry import init_default_scope

from lags.datasets.transforms import LaGSDropInstancesWithoutOccupancy

init_default_scope('mmdet3d')


def _results():
    inst = np.zeros((4, 3, 2), dtype=np.int64)
    mask = np.zeros((4, 3, 2), dtype=bool)
    inst[0, 0, 0] = 5  # id 5: one visible voxel
    mask[0, 0, 0] = True
    inst[1, :, :] = 7  # id 7: six voxels, none visible
    inst[2, 0, 0] = 9  # id 9: two voxels, one visible
    inst[2, 1, 0] = 9
    mask[2, 1, 0] = True
    mask[3] = True  # visible but no instance
    # id 11 has no voxel at all
    ids = np.array([5, 7, 9, 11])
    boxes = LiDARInstance3DBoxes(torch.arange(4 * 9, dtype=torch.float32).reshape(4, 9), box_dim=9)
    ann = dict(gt_bboxes_3d=boxes, gt_labels_3d=np.array([0, 1, 2, 3]), instance_ids=ids.copy(), other='kept')
    return dict(gt_pano_inst=inst, mask_camera=mask, ann_info=ann, token='t0')


def test_drops_exactly_the_instances_without_a_visible_voxel():
    t = TRANSFORMS.build(dict(type='LaGSDropInstancesWithoutOccupancy'))
    src = _results()
    out = t(src)
    ann = out['ann_info']
    assert ann['instance_ids'].tolist() == [5, 9]
    assert ann['gt_labels_3d'].tolist() == [0, 2]
    assert ann['gt_bboxes_3d'].tensor[:, 0].tolist() == [0.0, 18.0]
    assert ann['other'] == 'kept'
    assert out['gt_pano_inst'][1].max() == 7  # the voxel labels are not touched


def test_min_voxels_no_mask_and_top_level_keys():
    res = _results()
    ann = res.pop('ann_info')
    res.update(
        gt_bboxes_3d=ann['gt_bboxes_3d'],
        gt_labels_3d=ann['gt_labels_3d'],
        gt_instance_ids=ann['instance_ids'],
    )
    out = LaGSDropInstancesWithoutOccupancy(mask_key=None, min_voxels=2)(res)
    assert out['gt_instance_ids'].tolist() == [7, 9]
    assert out['gt_labels_3d'].tolist() == [1, 2]
    assert len(out['gt_bboxes_3d']) == 2


def test_frame_left_without_instances_is_dropped_or_kept():
    res = _results()
    res['mask_camera'][:] = False
    assert LaGSDropInstancesWithoutOccupancy()(res) is None
    res = _results()
    res['mask_camera'][:] = False
    out = LaGSDropInstancesWithoutOccupancy(drop_empty=False)(res)
    assert out['ann_info']['instance_ids'].tolist() == []


def test_errors_are_named():
    res = _results()
    res['mask_camera'] = res['mask_camera'][:2]
    with pytest.raises(ValueError, match='mask_camera has shape'):
        LaGSDropInstancesWithoutOccupancy()(res)
    res = _results()
    res.pop('ann_info')
    with pytest.raises(KeyError, match='no instance ids'):
        LaGSDropInstancesWithoutOccupancy()(res)
    with pytest.raises(ValueError, match='min_voxels'):
        LaGSDropInstancesWithoutOccupancy(min_voxels=0)


def test_in_a_dataset_pipeline_on_the_small_world(tmp_path):
    """Inside a real pipeline (synthetic world): the packed boxes are the instances seen by the
    cameras, and each kept id owns a visible voxel."""
    import os.path as osp

    from mmdet3d.registry import DATASETS
    from mmengine.config import Config

    from lags.datasets.synthetic import CameraRig, LidarSpec, SyntheticWorldConfig, write_synthetic_dataset
    from tests.conftest import REPO_ROOT

    root = str(tmp_path)
    world = SyntheticWorldConfig(grid_shape=(40, 40, 8), occ_range=(-16.0, -16.0, -1.0, 16.0, 16.0, 5.4))
    write_synthetic_dataset(
        root, 2, 3, 0, world, CameraRig(image_size=(64, 112)), LidarSpec(num_beams=8, num_azimuths=90)
    )
    cfg = Config.fromfile(osp.join(REPO_ROOT, 'configs', '_base_', 'datasets', 'synthetic_panoptic.py'))
    ds_cfg = cfg.train_dataloader.dataset
    ds_cfg.data_root = root
    pipeline = list(ds_cfg.pipeline)
    pipeline.insert(len(pipeline) - 1, dict(type='LaGSDropInstancesWithoutOccupancy', drop_empty=False))
    plain = DATASETS.build(ds_cfg)
    ds_cfg.pipeline = pipeline
    filtered = DATASETS.build(ds_cfg)
    dropped = 0
    for i in range(len(plain)):
        before = plain[i]['data_samples']
        after = filtered[i]['data_samples']
        inst, mask = after.gt_pano_inst, after.mask_camera
        visible = set(inst[mask].unique().tolist()) - {0}
        ids_before = before.gt_instances_3d.instance_ids.tolist()
        ids_after = after.gt_instances_3d.instance_ids.tolist()
        assert ids_after == [k for k in ids_before if k in visible]
        dropped += len(ids_before) - len(ids_after)
        assert len(after.gt_instances_3d.bboxes_3d) == len(ids_after) == len(after.gt_instances_3d.labels_3d)
    assert dropped > 0  # the small world has instances outside the cameras' view
