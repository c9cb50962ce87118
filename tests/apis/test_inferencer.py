"""``LaGSInferencer``: online == offline, per-inferencer state, refused frames, outputs and files."""

from __future__ import annotations

import copy
import re

import mmcv
import numpy as np
import pytest
import torch

from lags.apis import DEFAULT_MAX_TIME_GAP_S, FrameError, LaGSInferencer, frame_from_info, scene_frames
from lags.apis.frames import check_intrinsics, check_rigid, validate_frame
from lags.evaluation.functional.prediction_io import load_prediction, prediction_path
from tests.apis.world import FRAMES_PER_SCENE as N
from tests.apis.world import SMALL_MODEL, SMOKE_S2, VAL_INFOS


@pytest.fixture(scope='module')
def offline(inferencer, world) -> list:
    """``tools/test.py``'s path over the same frames: the config's test dataset (with points, depth and
    GT), in the sampler's order, one frame per ``model.test_step`` on the model's own tracker, the
    global generator seeded as the inferencer's stream (seed 0) before the first frame."""
    from mmdet3d.registry import DATASETS
    from mmengine.dataset import pseudo_collate

    cfg = copy.deepcopy(inferencer.cfg.test_dataloader.dataset)
    cfg.update(data_root=world + '/', ann_file=VAL_INFOS)
    dataset = DATASETS.build(cfg)
    model = inferencer.model
    model.tracker.reset()
    outside = torch.get_rng_state()
    torch.manual_seed(0)
    with torch.no_grad():
        samples = [model.test_step(pseudo_collate([dataset[i]]))[0] for i in range(len(dataset))]
    model.tracker.reset()
    torch.set_rng_state(outside)
    return samples


def _same(a: dict, b: dict) -> None:
    np.testing.assert_array_equal(a['pano_sem'], b['pano_sem'])
    np.testing.assert_array_equal(a['pano_inst'], b['pano_inst'])
    for key in ('id', 'label', 'score', 'box', 'velocity'):
        np.testing.assert_array_equal(a['tracks'][key], b['tracks'][key], err_msg=key)


def test_online_steps_equal_offline_predict(online, offline, frames):
    assert len(online) == len(offline) == len(frames) == 2 * N
    for got, sample, frame in zip(online, offline, frames):
        assert got['token'] == sample.metainfo['token'] == str(frame['token'])
        assert got['sequence_start'] == sample.metainfo['sequence_start']
        np.testing.assert_array_equal(got['pano_sem'], sample.pred_pano_sem.numpy())
        np.testing.assert_array_equal(got['pano_inst'], sample.pred_pano_inst.numpy())
        # the track table is predict's pred_track_instances (the runtime tracker's reported tracks)
        np.testing.assert_array_equal(got['tracks']['id'], sample.pred_track_instances.ids.numpy())
        np.testing.assert_array_equal(got['tracks']['score'], sample.pred_track_instances.scores.numpy())
    # ids carry over within a scene (tracking really ran), new ones continue the count, and they
    # restart with the next scene
    first, second = set(online[0]['tracks']['id'].tolist()), set(online[1]['tracks']['id'].tolist())
    assert first & second and max(second) > max(first)
    assert online[N]['sequence_start'] and online[N]['tracks']['id'].min() == 1


def test_track_table_and_gaussians_have_documented_shapes(online, inferencer):
    out = online[1]
    tracks = out['tracks']
    k = len(tracks['id'])
    assert k > 0 and tracks['box'].shape == (k, 7) and tracks['velocity'].shape == (k, 2)
    assert tracks['label'].shape == tracks['score'].shape == (k,)
    thing = set(inferencer.model.panoptic_fusion_head.classes.thing)
    assert set(tracks['label'].tolist()) <= thing
    # every instance id in the volume is a reported track
    assert set(np.unique(out['pano_inst']).tolist()) - {0} <= set(tracks['id'].tolist())
    g = out['gaussians']
    num = sum(g['stream_sizes'])
    assert g['means'].shape == (num, 3) and g['scales'].shape == (num, 3) and g['rotations'].shape == (num, 4)
    assert g['opacities'].shape == (num,) and g['features'].shape[0] == num
    assert g['stream_names'] == ['fine', 'coarse']
    np.testing.assert_allclose(np.linalg.norm(g['rotations'], axis=1), 1.0, atol=1e-4)
    assert ((g['opacities'] > 0) & (g['opacities'] < 1)).all()


def test_two_interleaved_inferencers_equal_one_after_another(inferencer, online, frames):
    # one after another: a on scene 0 is `online` (a fresh inferencer's first scene), then b on scene 1
    alone = LaGSInferencer(inferencer.model)
    reference = online[:N] + [alone.step(f) for f in frames[N:]]
    a, b = LaGSInferencer(inferencer.model), LaGSInferencer(inferencer.model)
    got: dict[int, dict] = {}
    for i in range(N):  # scene 0 frame i on a, scene 1 frame i on b
        got[i] = a.step(frames[i])
        got[N + i] = b.step(frames[N + i])
    for i in range(2 * N):
        _same(got[i], reference[i])
    # seeded streams: the same frames on another seed give other Gaussians (the sampling is random)
    other = LaGSInferencer(inferencer.model, seed=1).step(frames[0], return_gaussians=True)
    assert not np.array_equal(other['gaussians']['means'], online[0]['gaussians']['means'])


def _shift(frame: dict, **changes) -> dict:
    out = dict(frame)
    out.update(changes)
    return out


def _bad_frames(frames: list[dict]) -> dict:
    good = frames[1]
    cams = list(good['images'])
    small = np.zeros((32, 56, 3), np.uint8)
    scaled = np.asarray(good['cam2ego'][cams[2]], dtype=np.float64).copy()
    scaled[:3, :3] *= 1.1
    sheared = np.asarray(good['ego2global'], dtype=np.float64).copy()
    sheared[0, 1] += 0.2
    return {
        'missing camera': (
            _shift(good, images={c: v for c, v in good['images'].items() if c != cams[3]}),
            re.escape(f"lacks the cameras ['{cams[3]}']"),
        ),
        'wrong image size': (
            _shift(good, images={**good['images'], cams[1]: small}),
            re.escape(f'frame[images][{cams[1]}] is 32 x 56'),
        ),
        'non-rigid cam2ego': (
            _shift(good, cam2ego={**good['cam2ego'], cams[2]: scaled}),
            re.escape(f'frame[cam2ego][{cams[2]}] is not rigid'),
        ),
        'non-rigid ego2global': (_shift(good, ego2global=sheared), r'frame\[ego2global\] is not rigid'),
        'time going backwards': (
            _shift(good, timestamp=float(frames[0]['timestamp']) - 1.0),
            'is before the previous frame',
        ),
        'missing key': ({k: v for k, v in good.items() if k != 'lidar2ego'}, r"lacks \['lidar2ego'\]"),
        'bad intrinsics': (
            _shift(good, cam2img={**good['cam2img'], cams[0]: np.zeros((3, 3))}),
            'is not a pinhole matrix',
        ),
    }


BAD_KINDS = (
    'missing camera',
    'wrong image size',
    'non-rigid cam2ego',
    'non-rigid ego2global',
    'time going backwards',
    'missing key',
    'bad intrinsics',
)


@pytest.fixture(scope='module')
def primed(inferencer, frames):
    """An inferencer that has run frame 0 of scene 0."""
    stepper = LaGSInferencer(inferencer.model)
    stepper.step(frames[0])
    return stepper


@pytest.mark.parametrize('kind', BAD_KINDS)
def test_bad_frame_is_refused_with_its_message_and_state_unchanged(primed, frames, kind):
    frame, message = _bad_frames(frames)[kind]
    state, prev, done = primed._state, primed._prev_timestamp, primed._frames_done
    with pytest.raises(FrameError, match=message):
        primed.step(frame)
    assert primed._state is state and primed._prev_timestamp == prev and primed._frames_done == done


def test_next_good_frame_after_refused_ones_is_unaffected(inferencer, frames, online):
    stepper = LaGSInferencer(inferencer.model)
    _same(stepper.step(frames[0]), online[0])
    for frame, _ in _bad_frames(frames).values():
        with pytest.raises(FrameError):
            stepper.step(frame)
    _same(stepper.step(frames[1]), online[1])


def test_model_failure_mid_frame_restores_the_state(inferencer, frames, online, monkeypatch):
    stepper = LaGSInferencer(inferencer.model)
    stepper.step(frames[0])
    state = stepper._state

    def boom(*args, **kwargs):
        stepper.model.tracker.next_id = 10**6  # half-done work that must not survive
        raise RuntimeError('boom')

    with monkeypatch.context() as patch:
        patch.setattr(stepper.model, 'forward_frame', boom)
        with pytest.raises(RuntimeError, match='boom'):
            stepper.step(frames[1])
    assert stepper._state is state
    _same(stepper.step(frames[1]), online[1])


def test_images_as_arrays_give_the_same_frame_as_paths(inferencer, frames, online):
    frame = dict(frames[0])
    frame['images'] = {c: mmcv.imread(p) for c, p in frame['images'].items()}
    _same(LaGSInferencer(inferencer.model).step(frame), online[0])


def test_time_gap_and_new_sequence_restart_the_ids(inferencer, frames, online):
    stepper = LaGSInferencer(inferencer.model, max_time_gap=DEFAULT_MAX_TIME_GAP_S)
    stepper.step(frames[0])
    late = _shift(frames[0], timestamp=float(frames[0]['timestamp']) + 2 * DEFAULT_MAX_TIME_GAP_S)
    late.pop('new_sequence', None)
    out = stepper.step(late)
    # a fresh sequence: ids restart at 1 (the tracker births them in order)
    assert out['sequence_start'] and out['tracks']['id'].min() == 1
    assert not online[1]['sequence_start'] and online[1]['tracks']['id'].max() > out['tracks']['id'].max()
    # an explicit new_sequence allows going back in time; without it, going back is refused
    back = _shift(frames[0], timestamp=float(frames[0]['timestamp']) - 1.0)
    back.pop('new_sequence', None)
    assert stepper._sequence_start(dict(back, new_sequence=True), back['timestamp'])
    with pytest.raises(FrameError, match='before the previous frame'):
        stepper._sequence_start(back, back['timestamp'])
    # reset() forgets the sequence (tracks and time): the next frame starts a new one
    stepper.reset()
    assert stepper._sequence_start(back, back['timestamp']) and stepper._state['tracks'] is None
    with pytest.raises(ValueError, match='cfg_options cannot change a built model'):
        LaGSInferencer(inferencer.model, cfg_options={'model.decoder.num_layers': 2})
    with pytest.raises(ValueError, match='max_time_gap'):
        LaGSInferencer(inferencer.model, max_time_gap=0)


def test_call_writes_predictions_and_returns_datasamples(inferencer, frames, online, tmp_path):
    runner = LaGSInferencer(inferencer.model)
    out = runner(frames[:2], out_dir=str(tmp_path), return_datasamples=True)
    preds = out['predictions']
    assert len(preds) == 2 and all('data_sample' in p for p in preds)
    for pred, ref in zip(preds, online):
        sem, inst = load_prediction(prediction_path(tmp_path, pred['scene'], pred['token']), layout='ours')
        np.testing.assert_array_equal(sem, ref['pano_sem'])
        np.testing.assert_array_equal(inst, ref['pano_inst'])
        np.testing.assert_array_equal(pred['data_sample'].pred_pano_inst.numpy(), ref['pano_inst'])
    plain = LaGSInferencer(inferencer.model)(frames[:1])['predictions']
    assert 'data_sample' not in plain[0]
    with pytest.raises(ValueError, match='one frame at a time'):
        runner(frames[:2], batch_size=2)


def test_call_over_an_info_file_runs_scenes_in_order(inferencer, world, online, tmp_path):
    import pickle

    from lags.datasets.file_io import load_info_file

    infos = load_info_file(f'{world}/{VAL_INFOS}')
    # the last frame of scene 1, then the first of scene 0 (paths relative to the file's folder)
    infos['data_list'] = [infos['data_list'][-1], infos['data_list'][0]]
    small = tmp_path / 'infos.pkl'
    with open(small, 'wb') as f:
        pickle.dump(infos, f)
    for entry in infos['data_list']:
        for cam in entry['images'].values():
            (tmp_path / cam['img_path']).parent.mkdir(parents=True, exist_ok=True)
            (tmp_path / cam['img_path']).symlink_to(f'{world}/{cam["img_path"]}')
    preds = LaGSInferencer(inferencer.model)(str(small))['predictions']
    # scenes in order of first appearance, each a new sequence
    assert [p['token'] for p in preds] == [online[-1]['token'], online[0]['token']]
    assert [p['sequence_start'] for p in preds] == [True, True]


def test_weights_are_loaded_and_a_misfit_checkpoint_is_refused(inferencer, tmp_path):
    from lags.engine import CheckpointMismatchError

    path = tmp_path / 'w.pth'
    state = inferencer.model.state_dict()
    torch.save({'state_dict': state}, path)
    loaded = LaGSInferencer(SMOKE_S2, str(path), cfg_options=dict(SMALL_MODEL))
    assert not loaded.fresh_weights
    for key, value in loaded.model.state_dict().items():
        assert torch.equal(value, state[key]), key
    torch.save({'state_dict': {k: v for k, v in state.items() if not k.startswith('refiner.')}}, path)
    with pytest.raises(CheckpointMismatchError, match='refiner'):
        LaGSInferencer(SMOKE_S2, str(path), cfg_options=dict(SMALL_MODEL))


def test_check_rigid_and_intrinsics():
    pose = np.eye(4)
    pose[:3, 3] = (1.0, 2.0, 3.0)
    np.testing.assert_array_equal(check_rigid(pose, 'p'), pose)
    mirrored = np.diag([1.0, -1.0, 1.0, 1.0])
    with pytest.raises(FrameError, match=r'p is not rigid.*det -1'):
        check_rigid(mirrored, 'p')
    bad_row = pose.copy()
    bad_row[3, 0] = 0.5
    with pytest.raises(FrameError, match='last row'):
        check_rigid(bad_row, 'p')
    with pytest.raises(FrameError, match=r'p must be a \(4, 4\)'):
        check_rigid(np.eye(3), 'p')
    with pytest.raises(FrameError, match='non-finite'):
        check_rigid(np.full((4, 4), np.nan), 'p')
    k = np.array([[100.0, 0, 50], [0, 100.0, 30], [0, 0, 1]])
    np.testing.assert_array_equal(check_intrinsics(k, 'k'), k)
    with pytest.raises(FrameError, match='pinhole'):
        check_intrinsics(-k, 'k')


def test_validate_frame_derives_lidar2cam_and_accepts_lists(frames):
    frame = dict(frames[0])
    cams = list(frame['images'])
    expected = [np.asarray(frame['lidar2cam'][c], dtype=np.float64) for c in cams]
    frame.pop('lidar2cam')
    listed = dict(
        frame, images=[frame['images'][c] for c in cams], cam2img=[frame['cam2img'][c] for c in cams]
    )
    info, size = validate_frame(listed, cams, None)
    assert size == (64, 112)
    for cam, want in zip(cams, expected):
        np.testing.assert_allclose(info['images'][cam]['lidar2cam'], want, atol=1e-5)
    with pytest.raises(FrameError, match='has 5 entries, the rig has 6 cameras'):
        validate_frame(dict(listed, images=listed['images'][:5]), cams, None)
    with pytest.raises(FrameError, match='is 64 x 112 .* model size is 32 x 56'):
        validate_frame(listed, cams, (32, 56))


def test_frame_from_info_and_scene_order():
    infos = [
        dict(
            token=t,
            scene_token=s,
            frame_idx=i,
            timestamp=10.0 * n + i,
            ego2global=np.eye(4),
            images={
                'CAM': dict(img_path=f'{t}.jpg', cam2img=np.eye(3), lidar2cam=np.eye(4), cam2ego=np.eye(4))
            },
            lidar_points=dict(lidar2ego=np.eye(4)),
        )
        for n, (t, s, i) in enumerate([('b1', 'B', 1), ('a0', 'A', 0), ('b0', 'B', 0), ('a1', 'A', 1)])
    ]
    frames = scene_frames(infos, '/root')
    assert [f['token'] for f in frames] == ['b0', 'b1', 'a0', 'a1']
    assert [f['new_sequence'] for f in frames] == [True, False, True, False]
    assert frames[0]['images'] == {'CAM': '/root/b0.jpg'} and frames[0]['scene'] == 'B'
    with pytest.raises(FrameError, match="lacks 'timestamp'"):
        frame_from_info({'images': {}, 'ego2global': np.eye(4)})


BASELINES = ('perframe', 'minvis', 'ctvis', 'lca', 'ab3dmot')


@pytest.mark.parametrize('method', BASELINES)
def test_association_baselines_are_served_as_tools_test_runs_them(method, world, frames):
    """Every association-baseline config (``model.tracker`` a ``LaGSAssociator``) steps online and
    gives ``tools/test.py``'s outputs (the config's test dataset, ``model.test_step``, the same seed);
    the track table lists exactly the ids of ``pano_inst``, with their fused class, score and box."""
    import os.path as osp

    from mmdet3d.registry import DATASETS
    from mmengine.dataset import pseudo_collate

    from tests.conftest import REPO_ROOT

    config = osp.join(REPO_ROOT, 'configs', 'baselines', f'{method}_lags-smoke_r18_synthetic.py')
    torch.manual_seed(0)
    stepper = LaGSInferencer(config, cfg_options=dict(SMALL_MODEL), seed=0)
    online = [stepper.step(f) for f in frames]
    cfg = copy.deepcopy(stepper.cfg.test_dataloader.dataset)
    cfg.update(data_root=world + '/', ann_file=VAL_INFOS)
    dataset = DATASETS.build(cfg)
    model = stepper.model
    state = model.tracker.get_state()
    outside = torch.get_rng_state()
    torch.manual_seed(0)
    with torch.no_grad():
        offline = [model.test_step(pseudo_collate([dataset[i]]))[0] for i in range(len(dataset))]
    torch.set_rng_state(outside)
    model.tracker.set_state(state)
    assert len(online) == len(offline) == 2 * N
    for got, sample in zip(online, offline):
        np.testing.assert_array_equal(got['pano_inst'], sample.pred_pano_inst.numpy())
        np.testing.assert_array_equal(got['pano_sem'], sample.pred_pano_sem.numpy())
        present = np.unique(got['pano_inst'][got['pano_inst'] > 0])
        np.testing.assert_array_equal(np.sort(got['tracks']['id']), present)
        # predict wrote the same tracks into the data sample (the inferencer reads them there)
        np.testing.assert_array_equal(sample.pred_track_instances.ids.numpy(), got['tracks']['id'])
        tracks = got['tracks']
        assert len(tracks['label']) == len(tracks['score']) == len(tracks['box']) == len(tracks['id'])
    assert any(len(got['tracks']['id']) for got in online), 'no instance at all: the test would be vacuous'
