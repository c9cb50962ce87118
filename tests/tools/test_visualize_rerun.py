"""``tools/visualize_rerun.py``: the .rrd read back with rerun's own API."""

from __future__ import annotations

import numpy as np
import pytest

rr = pytest.importorskip('rerun', reason='Rerun recordings need the vis extra (pip install -e .[vis])')
rdf = pytest.importorskip('rerun.dataframe')

from tests.apis.world import shared_inferencer, shared_world, tool, val_frames  # noqa: E402

FRAMES = 2


@pytest.fixture(scope='module')
def recording(tmp_path_factory):
    from lags.apis import LaGSInferencer

    world = shared_world(tmp_path_factory)
    inferencer = LaGSInferencer(shared_inferencer(world).model)
    vis = tool('visualize_rerun')
    path = str(tmp_path_factory.mktemp('rrd') / 'run.rrd')
    recorder = vis.RerunRecorder(path, inferencer)
    results = []
    for frame in val_frames(world)[:FRAMES]:
        results.append(inferencer.step(frame, return_gaussians=True))
        recorder.log(frame, results[-1])
    recorder.close()
    return vis, rdf.load_recording(path), results


def _column(table, entity: str, component: str):
    names = [n for n in table.column_names if n.startswith(f'{entity}:') and n.endswith(component)]
    assert names, f'{entity}:{component} not in {table.column_names}'
    return table.column(names[0]).to_pylist()


def test_recording_has_the_entities_and_one_row_per_frame(recording):
    _, rec, _ = recording
    paths = {c.entity_path for c in rec.schema().component_columns()}
    for entity in (
        '/world/grid',
        '/world/trajectory',
        '/world/grid/pred/class',
        '/world/grid/pred/track',
        '/world/grid/gt/class',
        '/world/grid/gt/track',
        '/world/grid/gaussians/fine',
        '/world/grid/gaussians/coarse',
        '/cameras/CAM_FRONT/image',
        '/cameras/CAM_FRONT/voxels',
    ):
        assert entity in paths, (entity, sorted(paths))
    table = rec.view(index='frame', contents='/**').select().read_all()
    assert table.column('frame').to_pylist() == list(range(FRAMES))


def test_track_colours_are_constant_over_time_and_classes_use_the_palette(recording):
    vis, rec, results = recording
    table = rec.view(index='frame', contents='/world/grid/pred/**').select().read_all()
    ids = _column(table, '/world/grid/pred/track', 'ClassId')
    colours = _column(table, '/world/grid/pred/track', 'Color')
    seen: dict[int, int] = {}
    repeated = 0
    for frame_ids, frame_colours in zip(ids, colours):
        for track, colour in zip(frame_ids, frame_colours):
            repeated += track in seen
            assert seen.setdefault(track, colour) == colour, track
    assert repeated > 0  # some track lives over several frames
    # the recorded ids are the predicted volume's, frame by frame
    for frame_ids, result in zip(ids, results):
        assert set(frame_ids) == set(np.unique(result['pano_inst']).tolist()) - {0}
    classes = _column(table, '/world/grid/pred/class', 'ClassId')[0]
    class_colours = _column(table, '/world/grid/pred/class', 'Color')[0]
    from lags.datasets.occ3d_classes import OCC3D_NUSCENES_PALETTE

    for cls, colour in list(zip(classes, class_colours))[:50]:
        r, g, b = OCC3D_NUSCENES_PALETTE[cls]
        assert colour == (r << 24) | (g << 16) | (b << 8) | 255


def test_gt_voxels_are_the_label_files_with_stable_track_colours(recording, tmp_path_factory):
    _, rec, results = recording
    frames = val_frames(shared_world(tmp_path_factory))[:FRAMES]
    table = rec.view(index='frame', contents='/world/grid/gt/**').select().read_all()
    ids = _column(table, '/world/grid/gt/track', 'ClassId')
    colours = _column(table, '/world/grid/gt/track', 'Color')
    classes = _column(table, '/world/grid/gt/class', 'ClassId')
    seen: dict[int, int] = {}
    for t, frame in enumerate(frames):
        labels = np.load(frame['occ_path'])
        sem, inst = labels['semantics'], labels['instances']
        drawn = (sem != 17) & (sem != 255)
        assert len(classes[t]) == int(drawn.sum())
        assert sorted(set(ids[t])) == sorted(set(np.unique(inst[drawn]).tolist()) - {0})
        for track, colour in zip(ids[t], colours[t]):
            assert seen.setdefault(track, colour) == colour, track
    assert set(ids[0]) & set(ids[1])  # a GT object seen in both frames kept its colour


def test_track_colours_are_a_function_of_the_id(recording):
    vis, _, _ = recording
    a = vis.track_colours(np.array([1, 2, 3, 1]))
    assert a.shape == (4, 3) and a.dtype == np.uint8
    np.testing.assert_array_equal(a[0], a[3])
    assert len({tuple(c) for c in a[:3]}) == 3


def test_voxel_centres_and_projected_voxels(recording):
    vis, rec, _ = recording
    centres = vis.voxel_centres(
        np.array([[0, 0, 0], [2, 1, 0]]), (-4.0, -4.0, -1.0, 4.0, 4.0, 3.0), (0.5, 0.5, 1.0)
    )
    np.testing.assert_allclose(centres, [[-3.75, -3.75, -0.5], [-2.75, -3.25, -0.5]])
    table = rec.view(index='frame', contents='/cameras/CAM_FRONT/**').select().read_all()
    points = _column(table, '/cameras/CAM_FRONT/voxels', 'Position2D')[0]
    assert len(points) > 0 and all(0 <= u < 112 and 0 <= v < 64 for u, v in points)
