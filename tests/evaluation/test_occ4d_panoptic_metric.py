"""Occ4DPanopticMetric: registry, process/compute_metrics in percent, the multi-rank merge path
(as mmengine's collect_results combines ranks, padding included), both regions, saving."""

from __future__ import annotations

import math
import re
from itertools import chain, zip_longest

import numpy as np
import pytest
import torch

from lags.evaluation.functional import load_prediction, prediction_path
from lags.evaluation.metrics import Occ4DPanopticMetric
from lags.evaluation.metrics import occ4d_panoptic_metric as metric_module

from .helpers import SMALL_CFG, accumulate, random_frames

SMALL_NAMES = ('other', 'thing_a', 'thing_b', 'stuff_a', 'stuff_b', 'free')


def _samples(frames, as_tensor=False):
    samples = []
    for seq, t, gs, gi, ps, pi, m in frames:
        convert = torch.from_numpy if as_tensor else np.asarray
        samples.append(
            dict(
                scene_token=seq,
                frame_idx=t,
                token=f'{seq}-tok{t}',
                gt_pano_sem=convert(gs),
                gt_pano_inst=convert(gi),
                pred_pano_sem=convert(ps),
                pred_pano_inst=convert(pi),
                mask_camera=convert(m),
            )
        )
    return samples


def _metric(**kwargs):
    return Occ4DPanopticMetric(**SMALL_CFG, class_names=SMALL_NAMES, **kwargs)


def _percent(result, suffix=''):
    return {
        f'{k}{suffix}': 100 * result[k]
        for k in ('STQ', 'AQ', 'STQ_1', 'AQ_1', 'mIoU', 'mIoU_things', 'mIoU_stuff', 'IoU')
    }


def _assert_metrics_equal(actual, expected):
    assert set(actual) == set(expected)
    for key, value in expected.items():
        assert actual[key] == pytest.approx(value, rel=1e-12, nan_ok=True), key


def test_registered_in_mmdet3d_metrics_with_nuscenes_defaults():
    from mmdet3d.registry import METRICS

    # module_dict, not METRICS.get/build: those first import all of mmdet3d.evaluation (~10 s).
    metric = METRICS.module_dict['Occ4DPanopticMetric']()
    assert isinstance(metric, Occ4DPanopticMetric)
    assert metric.accumulator_cfg == dict(
        num_classes=18, free_label=17, thing_classes=tuple(range(1, 11)), ignore_label=255
    )
    assert metric.regions == ('visible',) and metric.class_names[17] == 'free'


def test_process_and_compute_report_percent_for_both_regions(monkeypatch):
    logged = []
    monkeypatch.setattr(metric_module, 'print_log', lambda msg, **kw: logged.append(msg))
    frames = random_frames(np.random.default_rng(0))
    metric = _metric(regions=('visible', 'occupied'))
    samples = _samples(frames)
    metric.process({}, samples[:5])
    metric.process({}, samples[5:])
    metrics = metric.compute_metrics(metric.results)
    expected = {
        **_percent(accumulate(frames, **SMALL_CFG, region='visible').compute()),
        **_percent(accumulate(frames, **SMALL_CFG, region='occupied').compute(), '_occupied'),
    }
    _assert_metrics_equal(metrics, expected)
    assert metrics['AQ'] != metrics['AQ_occupied']
    # The per-class table went to the log, with class names and both regions.
    assert len(logged) == 1 and 'thing_a' in logged[0] and 'occupied' in logged[0] and 'free' not in logged[0]


def test_det3d_data_samples_and_dicts_give_the_same_numbers():
    from mmdet3d.structures import Det3DDataSample

    frames = random_frames(np.random.default_rng(1), num_sequences=2, num_frames=2)
    elements = []
    for sample in _samples(frames, as_tensor=True):
        meta = {k: sample.pop(k) for k in ('scene_token', 'frame_idx', 'token')}
        element = Det3DDataSample(metainfo=meta)
        for key, value in sample.items():
            setattr(element, key, value)
        elements.append(element)
    from_elements, from_dicts = _metric(), _metric()
    from_elements.process({}, elements)
    from_dicts.process({}, _samples(frames))
    _assert_metrics_equal(
        from_elements.compute_metrics(from_elements.results), from_dicts.compute_metrics(from_dicts.results)
    )


def _collect_results_like_mmengine(rank_results, size):
    """mmengine.dist.collect_results: interleave the ranks' lists, drop the padding past ``size``."""
    ordered = [r for r in chain.from_iterable(zip_longest(*rank_results)) if r is not None]
    return ordered[:size]


def test_two_ranks_with_sampler_padding_merge_to_the_single_process_result():
    frames = random_frames(np.random.default_rng(2), num_sequences=3, num_frames=3)  # 9 frames
    samples = _samples(frames)
    world_size, size = 2, len(samples)
    # DefaultSampler(shuffle=False): pad to a multiple of the world size by repeating the start.
    indices = list(range(size)) + list(range(world_size - size % world_size))
    ranks = [_metric(regions=('visible', 'occupied')) for _ in range(world_size)]
    for rank, metric in enumerate(ranks):
        for index in indices[rank::world_size]:
            metric.process({}, [samples[index]])
    # Records carry counts only, never the voxel arrays.
    record = ranks[0].results[0]
    assert not any(isinstance(v, np.ndarray) and v.size >= frames[0][2].size for v in _leaves(record))
    collected = _collect_results_like_mmengine([m.results for m in ranks], size)
    single = _metric(regions=('visible', 'occupied'))
    single.process({}, samples)
    _assert_metrics_equal(ranks[0].compute_metrics(collected), single.compute_metrics(single.results))
    # Without dropping the padding, the duplicated frame is caught instead of counted twice.
    padded = _collect_results_like_mmengine([m.results for m in ranks], len(indices))
    with pytest.raises(
        ValueError, match=r"frame 0 \(token 'scene-0-tok0'\) of scene 'scene-0' was scored twice"
    ):
        ranks[0].compute_metrics(padded)


def _leaves(obj):
    if isinstance(obj, dict):
        for value in obj.values():
            yield from _leaves(value)
    elif isinstance(obj, list | tuple):
        for value in obj:
            yield from _leaves(value)
    else:
        yield obj


def test_evaluate_adds_the_prefix():
    frames = random_frames(np.random.default_rng(3), num_sequences=1, num_frames=2)
    metric = _metric()
    metric.process({}, _samples(frames))
    metrics = metric.evaluate(len(frames))
    assert set(metrics) == {f'occ4d/{k}' for k in _percent(accumulate(frames, **SMALL_CFG).compute())}
    assert metric.results == []


def test_missing_key_is_named():
    sample = _samples(random_frames(np.random.default_rng(4), num_sequences=1, num_frames=1))[0]
    del sample['mask_camera']
    with pytest.raises(KeyError, match='mask_camera'):
        _metric().process({}, [sample])


def test_bad_settings_raise():
    with pytest.raises(ValueError, match='class_names has 2 names but num_classes=6'):
        Occ4DPanopticMetric(**SMALL_CFG, class_names=('a', 'b'))
    with pytest.raises(ValueError, match='regions must be'):
        _metric(regions=('visible', 'legacy'))
    with pytest.raises(ValueError, match='free_label'):
        Occ4DPanopticMetric(free_label=20)


def test_save_dir_writes_the_offline_format(tmp_path):
    frames = random_frames(np.random.default_rng(5), num_sequences=2, num_frames=2)
    metric = _metric(save_dir=str(tmp_path))
    metric.process({}, _samples(frames, as_tensor=True))
    for seq, t, _, _, ps, pi, _ in frames:
        sem, inst = load_prediction(prediction_path(tmp_path, seq, f'{seq}-tok{t}'), ps.shape, layout='ours')
        np.testing.assert_array_equal(sem, ps)
        np.testing.assert_array_equal(inst, pi)
    sample = _samples(frames)[0]
    del sample['token']
    with pytest.raises(KeyError, match='token'):
        metric.process({}, [sample])
    assert not math.isnan(metric.compute_metrics(metric.results)['AQ'])


def test_save_layout_official_writes_the_releases_files(tmp_path):
    frames = random_frames(np.random.default_rng(6), num_sequences=1, num_frames=2)
    for frame in frames:
        frame[5].flat[0] = 1  # our first track id: the release's track 0
    metric = _metric(save_dir=str(tmp_path), save_layout='official')
    metric.process({}, _samples(frames, as_tensor=True))
    for seq, t, _, _, ps, pi, _ in frames:
        path = prediction_path(tmp_path, seq, f'{seq}-tok{t}')
        raw = np.load(path)
        assert 'layout' not in raw.files  # the release's files carry no marker
        np.testing.assert_array_equal(raw['pano_sem'], ps.transpose(2, 1, 0))  # [Z, Y, X]
        # the release's ids: -1 = none, numbered from 0 (our id k is its k - 1), int64
        np.testing.assert_array_equal(raw['pano_inst'], np.where(pi == 0, -1, pi - 1).transpose(2, 1, 0))
        assert raw['pano_sem'].dtype == raw['pano_inst'].dtype == np.int64
        assert (raw['pano_inst'] == 0).any()  # our id 1 is the release's valid track 0
        assert str(raw['sample_id']) == f'{seq}-tok{t}' and str(raw['sequence_id']) == str(seq)
        sem, inst = load_prediction(path, ps.shape, layout='official')
        np.testing.assert_array_equal(sem, ps)
        np.testing.assert_array_equal(inst, pi)
    with pytest.raises(ValueError, match='save_layout'):
        _metric(save_layout='zyx')


def test_table_names_come_from_the_dataset_when_not_given():
    metric = Occ4DPanopticMetric(**SMALL_CFG)
    assert metric.class_names == tuple(f'class_{i}' for i in range(6))  # nothing known yet
    metric.dataset_meta = dict(classes=tuple('abcdef'))
    assert metric.class_names == tuple('abcdef')
    metric.dataset_meta = dict(classes=('only', 'two'))  # a mismatching list is not used
    assert metric.class_names == tuple(f'class_{i}' for i in range(6))
    assert Occ4DPanopticMetric().class_names[17] == 'free'  # nuScenes defaults


# ---------------------------------------------------------------- frame identity (no frame twice)
def test_a_sample_without_a_token_is_refused():
    sample = _samples(random_frames(np.random.default_rng(6), num_sequences=1, num_frames=1))[0]
    del sample['token']
    with pytest.raises(KeyError, match='token or sample_idx'):
        _metric().process({}, [sample])
    sample['sample_idx'] = 12  # the other frame-token key will do
    metric = _metric()
    metric.process({}, [sample])
    assert metric.results[0]['token'] == 12


def test_a_frame_processed_twice_on_one_rank_is_an_error_naming_it():
    frames = random_frames(np.random.default_rng(7), num_sequences=2, num_frames=2)
    samples = _samples(frames)
    metric = _metric()
    metric.process({}, samples + [samples[2]])
    with pytest.raises(
        ValueError, match=r"frame 0 \(token 'scene-1-tok0'\) of scene 'scene-1' was scored twice"
    ):
        metric.compute_metrics(metric.results)
    # Same token at another position: also the same frame.
    relabelled = dict(samples[2], frame_idx=5)
    metric = _metric()
    metric.process({}, samples + [relabelled])
    with pytest.raises(ValueError, match=r"frame 5 \(token 'scene-1-tok0'\).*first as frame 0"):
        metric.compute_metrics(metric.results)


def test_two_ranks_scoring_the_same_frame_is_caught_on_the_merge_path():
    """A sampler that gives one frame to two ranks and none to another (not padding): the
    collected records still hold the copy, and both the record check and STQAccumulator.merge
    refuse it."""
    frames = random_frames(np.random.default_rng(8), num_sequences=2, num_frames=2)  # 4 frames
    samples = _samples(frames)
    ranks = [_metric(), _metric()]
    for rank, indices in enumerate(((0, 2), (2, 3))):  # sample 2 twice, sample 1 never
        for index in indices:
            ranks[rank].process({}, [samples[index]])
    collected = _collect_results_like_mmengine([m.results for m in ranks], len(samples))
    with pytest.raises(
        ValueError, match=r"frame 0 \(token 'scene-1-tok0'\) of scene 'scene-1' was scored twice"
    ):
        ranks[0].compute_metrics(collected)
    # The accumulators' own merge check (what remains if the records were merged directly).
    with pytest.raises(ValueError, match=r"cannot merge: 1 frame\(s\).*frame 0 of sequence 'scene-1'"):
        acc = metric_module.STQAccumulator(**SMALL_CFG)
        for record in collected:
            acc.merge(metric_module.STQAccumulator.from_state_dict(record['states']['visible']))


def test_tensor_metainfo_identifies_frames_by_value():
    frames = random_frames(np.random.default_rng(9), num_sequences=1, num_frames=2)
    samples = _samples(frames)
    samples[1] = dict(samples[1], frame_idx=torch.tensor(0), token=np.str_(samples[0]['token']))
    metric = _metric()
    metric.process({}, samples)
    assert metric.results[1]['frame_idx'] == 0 and type(metric.results[1]['frame_idx']) is int
    with pytest.raises(ValueError, match='scored twice'):
        metric.compute_metrics(metric.results)


def test_evaluate_raises_a_frame_scored_twice_and_clears_the_results():
    frames = random_frames(np.random.default_rng(10), num_sequences=1, num_frames=2)
    samples = _samples(frames)
    metric = _metric()
    metric.process({}, samples + [samples[0]])
    with pytest.raises(
        ValueError, match=r"frame 0 \(token 'scene-0-tok0'\) of scene 'scene-0' was scored twice"
    ):
        metric.evaluate(len(samples) + 1)
    assert metric.results == []
    metric.process({}, samples)  # the metric is usable again
    assert not math.isnan(metric.evaluate(len(samples))['occ4d/AQ'])


def test_every_rank_raises_when_rank_0_finds_a_frame_scored_twice(monkeypatch):
    """mmengine computes on rank 0 and broadcasts: the other ranks must raise rank 0's error
    rather than wait in the broadcast for a result that never comes."""
    from mmengine.evaluator import metric as base_module

    message = "frame 0 (token 't') of scene 's' was scored twice"
    sent = {}

    def broadcast_from_rank_0(objects):
        sent['before'] = list(objects)
        objects[0] = {f'occ4d/{metric_module.ERROR_KEY}': ('ValueError', message)}

    monkeypatch.setattr(base_module, 'is_main_process', lambda: False)
    monkeypatch.setattr(base_module, 'collect_results', lambda *args, **kwargs: None)
    monkeypatch.setattr(base_module, 'broadcast_object_list', broadcast_from_rank_0)
    metric = _metric()
    metric.process({}, _samples(random_frames(np.random.default_rng(11), num_sequences=1, num_frames=1)))
    with pytest.raises(ValueError, match=re.escape(f'on rank 0: {message}')):
        metric.evaluate(1)
    assert sent['before'] == [None]  # this rank computed nothing itself
    # Rank 0's side: its compute_metrics error goes into the broadcast, then it raises it too.
    monkeypatch.setattr(base_module, 'is_main_process', lambda: True)
    monkeypatch.setattr(base_module, 'collect_results', lambda results, size, *args, **kwargs: results * 2)
    monkeypatch.setattr(
        base_module, 'broadcast_object_list', lambda objects: sent.update(rank0=list(objects))
    )
    metric.process({}, _samples(random_frames(np.random.default_rng(11), num_sequences=1, num_frames=1)))
    with pytest.raises(ValueError, match='was scored twice'):
        metric.evaluate(2)
    ((kind, text),) = sent['rank0'][0].values()
    assert kind == 'ValueError' and 'was scored twice' in text
