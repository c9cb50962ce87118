"""Every data file the pipeline reads is named (with the key) when it cannot be read or parsed."""

from __future__ import annotations

import os.path as osp
import pickle
import struct
import zipfile

import numpy as np
import pytest
from mmdet3d.registry import DATASETS
from mmengine.registry import init_default_scope

from lags.datasets.converters.nuscenes_converter import load_scene_splits
from lags.datasets.converters.waymo_converter import load_pano_voxels, load_waymo_frames
from lags.datasets.file_io import DataFileError, load_info_file, load_json, load_npz, load_pickle
from lags.datasets.transforms import LaGSLoadMultiViewImages, LaGSLoadOccPanopticGT
from lags.datasets.visualization import load_sample

init_default_scope('mmdet3d')

GRID = (4, 3, 2)
#: A zip local file header is 30 bytes, ending with the name and extra-field lengths (2 x uint16).
LOCAL_HEADER_BYTES = 30


# ---------------------------------------------------------------- bad files, built in tmp_path
def good_labels(path, grid=GRID, compress=False) -> str:
    data = dict(
        semantics=np.full(grid, 17, np.uint8),
        instances=np.zeros(grid, np.int32),
        mask_camera=np.ones(grid, np.uint8),
        mask_lidar=np.zeros(grid, np.uint8),
    )
    (np.savez_compressed if compress else np.savez)(str(path), **data)
    return str(path)


def not_a_zip(path) -> str:
    path.write_bytes(b'this is not an npz archive at all')
    return str(path)


def truncated(path, keep=0.5) -> str:
    raw = path.read_bytes()
    path.write_bytes(raw[: int(len(raw) * keep)])
    return str(path)


def damaged_member(path, key='semantics') -> str:
    """Flips the last bytes of the stored (uncompressed) data of ``key``: its CRC no longer matches."""
    with zipfile.ZipFile(path) as archive:
        member = archive.getinfo(f'{key}.npy')
    raw = bytearray(path.read_bytes())
    start = member.header_offset + LOCAL_HEADER_BYTES
    name_len, extra_len = struct.unpack('<HH', raw[start - 4 : start])
    at = start + name_len + extra_len + member.compress_size - 4
    raw[at : at + 4] = bytes(255 - b for b in raw[at : at + 4])
    path.write_bytes(bytes(raw))
    return str(path)


def truncated_pickle(path) -> str:
    path.write_bytes(pickle.dumps(dict(metainfo={}, data_list=[dict(token=str(i)) for i in range(50)]))[:100])
    return str(path)


# ---------------------------------------------------------------- file_io helpers
def test_load_npz_reads_every_array(tmp_path):
    data = load_npz(good_labels(tmp_path / 'labels.npz', compress=True))
    assert sorted(data) == ['instances', 'mask_camera', 'mask_lidar', 'semantics']
    assert data['semantics'].shape == GRID and data['semantics'].dtype == np.uint8


@pytest.mark.parametrize(
    'damage, message',
    [
        (lambda p: not_a_zip(p), 'is not a readable .npz archive'),
        (lambda p: truncated(p), 'is not a readable .npz archive'),
        (lambda p: damaged_member(p), "key 'semantics' cannot be read"),
    ],
)
def test_load_npz_names_the_file_and_key(tmp_path, damage, message):
    path = good_labels(tmp_path / 'labels.npz')
    damage(tmp_path / 'labels.npz')
    with pytest.raises(DataFileError, match=message) as e:
        load_npz(path, what='occupancy labels')
    assert isinstance(e.value, ValueError) and f'occupancy labels {path}' in str(e.value)


def test_load_npz_rejects_a_single_npy_and_names_a_missing_file(tmp_path):
    np.save(tmp_path / 'a.npy', np.zeros(3))
    with pytest.raises(DataFileError, match=r'a\.npy is a single \.npy array'):
        load_npz(str(tmp_path / 'a.npy'))
    with pytest.raises(FileNotFoundError, match=r'labels not found: .*nowhere\.npz'):
        load_npz(str(tmp_path / 'nowhere.npz'), what='labels')


def test_load_pickle_names_the_file(tmp_path):
    good = tmp_path / 'good.pkl'
    good.write_bytes(pickle.dumps({'a': 1}))
    assert load_pickle(str(good)) == {'a': 1}
    for path in (truncated_pickle(tmp_path / 'cut.pkl'), not_a_zip(tmp_path / 'text.pkl')):
        with pytest.raises(DataFileError, match=rf'info file {path} is not a readable pickle'):
            load_pickle(path)
    with pytest.raises(FileNotFoundError, match='gone.pkl'):
        load_pickle(str(tmp_path / 'gone.pkl'))


def test_load_info_file_and_load_json_name_the_file(tmp_path):
    (tmp_path / 'infos.json').write_text('{"metainfo": {}, "data_list": []}')
    assert load_info_file(str(tmp_path / 'infos.json')) == {'metainfo': {}, 'data_list': []}
    (tmp_path / 'bad.json').write_text('{"metainfo": ')
    with pytest.raises(DataFileError, match=r'bad\.json is not valid JSON'):
        load_info_file(str(tmp_path / 'bad.json'))
    with pytest.raises(DataFileError, match=r'split file .*bad\.json is not valid JSON'):
        load_json(str(tmp_path / 'bad.json'), what='split file')
    with pytest.raises(FileNotFoundError, match=r'split file not found: .*none\.json'):
        load_json(str(tmp_path / 'none.json'), what='split file')
    with pytest.raises(DataFileError, match=r'cut\.pkl is not a readable pickle'):
        load_info_file(truncated_pickle(tmp_path / 'cut.pkl'))


# ---------------------------------------------------------------- training: LaGSLoadOccPanopticGT
@pytest.mark.parametrize(
    'damage, message',
    [
        (not_a_zip, 'occupancy labels .*labels.npz is not a readable .npz archive'),
        (truncated, 'occupancy labels .*labels.npz is not a readable .npz archive'),
        (damaged_member, "occupancy labels .*labels.npz: key 'semantics' cannot be read"),
    ],
)
def test_corrupt_labels_are_named_in_training(tmp_path, damage, message):
    good_labels(tmp_path / 'labels.npz')
    path = damage(tmp_path / 'labels.npz')
    with pytest.raises(ValueError, match=message):
        LaGSLoadOccPanopticGT(grid_shape=GRID)(dict(occ_path=path, token='tok'))


# ---------------------------------------------------------------- info files
@pytest.mark.parametrize('damage', [truncated_pickle, not_a_zip])
@pytest.mark.parametrize('dataset', ['Occ3DPanopticNuScenesDataset', 'Occ3DPanopticWaymoDataset'])
def test_unreadable_info_file_is_named_by_the_dataset(tmp_path, damage, dataset):
    path = damage(tmp_path / 'infos_train.pkl')
    with pytest.raises(DataFileError, match=rf'info file {path} is not a readable pickle'):
        DATASETS.build(dict(type=dataset, data_root=str(tmp_path), ann_file='infos_train.pkl', pipeline=[]))


@pytest.mark.parametrize(
    'content, err, message',
    [([1, 2], TypeError, 'is a dict with metainfo and data_list, got list'),
     (dict(metainfo={}), KeyError, r"lacks \['data_list'\]"),
     (dict(metainfo={}, data_list={}), TypeError, 'data_list must be a list, got dict')],
)  # fmt: skip
def test_info_file_of_the_wrong_structure_is_named(tmp_path, content, err, message):
    (tmp_path / 'infos.pkl').write_bytes(pickle.dumps(content))
    with pytest.raises(err, match=message) as e:
        DATASETS.build(
            dict(type='Occ3DPanopticNuScenesDataset', ann_file=str(tmp_path / 'infos.pkl'), pipeline=[])
        )
    assert 'infos.pkl' in str(e.value)


def test_converters_name_unreadable_inputs(tmp_path):
    path = truncated_pickle(tmp_path / 'waymo_infos_train.pkl')
    with pytest.raises(DataFileError, match=rf'Waymo info file {path} is not a readable pickle'):
        load_waymo_frames(path)
    good_labels(tmp_path / '000.npz')
    path = truncated(tmp_path / '000.npz')
    with pytest.raises(DataFileError, match=rf'TrackOcc panoptic labels {path} is not a readable'):
        load_pano_voxels(path, GRID)
    (tmp_path / 'splits.json').write_text('{"train": [')
    with pytest.raises(DataFileError, match=r'split file .*splits\.json is not valid JSON'):
        load_scene_splits('v1.0-mini', str(tmp_path / 'splits.json'), [])


def _tool(name: str):
    import importlib.util

    from tests.conftest import REPO_ROOT

    spec = importlib.util.spec_from_file_location(name, osp.join(REPO_ROOT, 'tools', f'{name}.py'))
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    return tool


def test_visualize_data_names_an_unreadable_info_file(tmp_path):
    path = truncated_pickle(tmp_path / 'infos.pkl')
    with pytest.raises(DataFileError, match=rf'{path} is not a readable pickle'):
        _tool('visualize_data').main([path, '--out-dir', str(tmp_path / 'vis')])


def test_create_data_names_an_unreadable_waymo_info_file(tmp_path):
    path = not_a_zip(tmp_path / 'waymo_infos_train.pkl')
    args = ['waymo', '--root-path', str(tmp_path), '--out-dir', str(tmp_path / 'out')]
    with pytest.raises(DataFileError, match=rf'Waymo info file {path} is not a readable pickle'):
        _tool('create_data').main([*args, '--train-info', path, '--val-info', path])


def test_visualization_names_corrupt_labels(tiny_world, tmp_path):
    with open(osp.join(tiny_world, 'synthetic_infos_val.pkl'), 'rb') as f:
        data = pickle.load(f)
    info = dict(data['data_list'][0], occ_path=not_a_zip(tmp_path / 'labels.npz'))
    with pytest.raises(DataFileError, match=r'sample .*: occupancy labels .*labels\.npz is not a readable'):
        load_sample(info, tiny_world, data['metainfo'])


# ---------------------------------------------------------------- images
def one_camera_results(img_path: str) -> dict:
    cam = dict(img_path=img_path, cam2img=np.eye(3).tolist(), lidar2cam=np.eye(4).tolist())
    return dict(token='tok', images=dict(CAM_FRONT=cam), ego2global=np.eye(4))


def test_deleted_or_undecodable_images_are_named(tmp_path):
    load = LaGSLoadMultiViewImages(camera_names=('CAM_FRONT',))
    with pytest.raises(FileNotFoundError, match=r'sample tok: CAM_FRONT image not found: .*gone\.jpg'):
        load(one_camera_results(str(tmp_path / 'gone.jpg')))
    for name, content in (('garbage.jpg', b'not a jpeg'), ('empty.jpg', b'')):
        (tmp_path / name).write_bytes(content)
        with pytest.raises(OSError, match=rf'sample tok: could not decode image .*{name}'):
            load(one_camera_results(str(tmp_path / name)))
