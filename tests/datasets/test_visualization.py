import glob
import importlib.util
import os.path as osp
import pickle

import cv2
import numpy as np
import pytest

from lags.datasets.visualization import (
    BOX_EDGES,
    EMPTY_COLOR,
    UNKNOWN_COLOR,
    bev_instances,
    bev_pixels,
    bev_semantics,
    box_corners,
    draw_boxes_on_bev,
    draw_boxes_on_image,
    instance_colors,
    load_sample,
)
from tests.conftest import PYTHON, REPO_ROOT, run_cli

# a camera at the LiDAR origin looking along +x: camera (x right, y down, z fwd) = (-y, -z, x)
K4 = np.array([[50.0, 0, 100, 0], [0, 50.0, 50, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
LIDAR2CAM = np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]])
LIDAR2IMG = K4 @ LIDAR2CAM
WHITE = [(255, 255, 255)]


def _blank():
    return np.zeros((100, 200, 3), np.uint8)


def _drawn(img, row, col):
    return img[row, col].any()


def test_box_corners_follow_mmdet3d_order():
    box = np.array([[1.0, 2.0, 3.0, 4.0, 2.0, 1.0, 0.7]])
    c = box_corners(box)[0]
    lengths = sorted(round(float(np.linalg.norm(c[a] - c[b])), 6) for a, b in BOX_EDGES)
    assert lengths == [1.0] * 4 + [2.0] * 4 + [4.0] * 4
    np.testing.assert_allclose(c.mean(0), box[0, :3])  # gravity centre
    heading = np.array([np.cos(0.7), np.sin(0.7)])
    # corners 4..7 are the front face: 2 m ahead of the centre along the heading
    np.testing.assert_allclose((c[4:, :2] - box[0, :2]) @ heading, 2.0)


def test_projected_box_corner_lands_on_the_wireframe():
    # box centre (10, 0, 0), 2 m cube: corner (9, 1, 1) -> camera (-1, -1, 9)
    # -> u = 100 - 50 / 9 = 94.44, v = 50 - 50 / 9 = 44.44
    img = draw_boxes_on_image(_blank(), np.array([[10.0, 0, 0, 2, 2, 2, 0]]), LIDAR2IMG, WHITE, thickness=1)
    assert _drawn(img, 44, 94)
    # corner (11, -1, -1) -> camera (1, 1, 11) -> (104.55, 54.55)
    assert _drawn(img, 55, 105) or _drawn(img, 54, 104)
    # the heading cross crosses the front face's centre (11, 0, 0) -> (100, 50)
    assert _drawn(img, 50, 100)
    # off every line (2 px from the diagonals and the edges) and far away: background
    assert not _drawn(img, 50, 97) and not _drawn(img, 10, 10) and not _drawn(img, 90, 190)


def test_edges_are_clipped_at_the_camera_plane():
    assert not draw_boxes_on_image(_blank(), np.array([[-10.0, 0, 0, 2, 2, 2, 0]]), LIDAR2IMG, WHITE).any()
    # a box through the camera plane facing backwards: the visible face (x = 2.5) spans pixels
    # u, v in [80, 120] x [30, 70]; its corner (2.5, 1, 1) -> (80, 30) is drawn. Projected without
    # clipping, the edge to the hidden corner (-1.5, 1, 1) would run to the mirrored pixel
    # (133, 83) through the face centre (100, 50), which must stay empty.
    img = draw_boxes_on_image(
        _blank(), np.array([[0.5, 0, 0, 4, 2, 2, np.pi]]), LIDAR2IMG, WHITE, thickness=1
    )
    assert _drawn(img, 30, 80) and _drawn(img, 70, 120)
    assert not _drawn(img, 50, 100)


def test_bev_semantics_has_the_palette_colour_at_the_known_cell():
    palette = [(10 * i, 255 - 10 * i, 3 * i) for i in range(10)]
    free = 9
    sem = np.full((6, 5, 3), free, np.uint8)
    sem[1, 3, 2] = 4  # top voxel of column (1, 3)
    sem[1, 3, 0] = 7  # below it
    sem[0, 4, 1] = 200  # beyond the palette (an ignore label)
    bev = bev_semantics(sem, palette, free)
    assert bev.shape == (6, 5, 3) and bev.dtype == np.uint8
    # column (i, j) -> pixel (X - 1 - i, Y - 1 - j)
    assert tuple(bev[4, 1]) == palette[4]
    assert tuple(bev[5, 0]) == UNKNOWN_COLOR
    assert tuple(bev[0, 0]) == EMPTY_COLOR
    assert (bev.reshape(-1, 3) != EMPTY_COLOR).any(1).sum() == 2
    # a mask hiding the top voxel shows the one below; scale repeats pixels
    mask = np.ones(sem.shape, bool)
    mask[1, 3, 2] = False
    big = bev_semantics(sem, palette, free, mask, scale=3)
    assert big.shape == (18, 15, 3)
    assert (big[12:15, 3:6] == palette[7]).all() and tuple(big[11, 3]) == EMPTY_COLOR


def test_bev_instances_colour_per_id():
    inst = np.zeros((4, 4, 2), np.int32)
    inst[0, 0, 0] = 5
    inst[2, 1, 0], inst[2, 1, 1] = 3, 12  # the top-most id wins
    bev = bev_instances(inst)
    np.testing.assert_array_equal(bev[3, 3], instance_colors([5])[0])
    np.testing.assert_array_equal(bev[1, 2], instance_colors([12])[0])
    assert tuple(bev[0, 0]) == EMPTY_COLOR
    # fixed per id, distinct over many ids
    np.testing.assert_array_equal(instance_colors([7, 7]), np.repeat(instance_colors([7]), 2, 0))
    assert len({tuple(c) for c in instance_colors(np.arange(1, 60))}) == 59


def test_bev_pixels_and_footprints_match_the_grid():
    occ_range, grid = (-4.0, -4.0, -1.0, 4.0, 4.0, 1.0), (8, 8, 2)
    # voxel (i, j) = (2, 6) has its centre at (-1.5, 2.5) -> pixel (col, row) = (8 - 1 - 6, 8 - 1 - 2)
    np.testing.assert_allclose(bev_pixels([[-1.5, 2.5]], occ_range, grid, 1), [[1, 5]])
    np.testing.assert_allclose(bev_pixels([[-1.5, 2.5]], occ_range, grid, 4), [[5.5, 21.5]])
    bev = np.zeros((32, 32, 3), np.uint8)
    out = draw_boxes_on_bev(bev, np.array([[0.0, 0, 0, 4, 2, 1, 0]]), WHITE, occ_range, grid, 4)
    # footprint corner (x, y) = (2, 1) -> col (4 - 1) * 4 - 0.5, row (4 - 2) * 4 - 0.5
    assert out[8, 12].any() and not out[20, 15].any() and not out[0, 0].any()
    # inside the footprint only the heading line is drawn: from the centre (15.5, 15.5) up to the
    # front edge (row 7.5), not below the centre
    assert out[11, 15].any() or out[11, 16].any()


def test_load_sample_of_the_demo_keyframe(nuscenes_demo_dir):
    (pkl,) = glob.glob(osp.join(nuscenes_demo_dir, '*.pkl'))
    with open(pkl, 'rb') as f:
        data = pickle.load(f)
    info = data['data_list'][0]
    s = load_sample(info, nuscenes_demo_dir, data['metainfo'])
    assert len(s['images']) == 6 and s['images'][0].shape == (900, 1600, 3)
    assert s['boxes'].shape == (69, 7) and s['labels'] is None and s['box_ids'] is None
    cam = info['images']['CAM_FRONT']
    k = np.eye(4)
    k[:3, :3] = cam['cam2img']
    np.testing.assert_allclose(s['lidar2img'][0], k @ np.asarray(cam['lidar2cam']))
    # mmdet3d's label order is mapped by name onto the Occ3D palette; label -1 is grey
    cars = [j for j, i in enumerate(info['instances']) if i['bbox_label_3d'] == 0]
    assert tuple(s['box_colors'][cars[0]]) == (0, 150, 245)
    ignored = [j for j, i in enumerate(info['instances']) if i['bbox_label_3d'] == -1]
    assert tuple(s['box_colors'][ignored[0]]) == UNKNOWN_COLOR
    bad = dict(info, images={'CAM_FRONT': dict(cam, img_path='missing.jpg')})
    with pytest.raises(FileNotFoundError, match='cannot read image .*missing.jpg'):
        load_sample(bad, nuscenes_demo_dir, data['metainfo'])


def _png(path):
    img = cv2.imread(path)
    assert img is not None, path
    return img


def test_cli_writes_pngs_for_the_synthetic_world(tiny_world, tmp_path):
    out = tmp_path / 'vis'
    run_cli([PYTHON, 'tools/visualize_data.py', osp.join(tiny_world, 'synthetic_infos_train.pkl'),
             '--out-dir', str(out), '--index', '0', '2', '--bev-scale', '2'])  # fmt: skip
    pngs = sorted(glob.glob(str(out / '*.png')))
    assert [osp.basename(p)[:5] for p in pngs] == ['00000', '00002']
    img = _png(pngs[0])
    assert img.shape[0] > 400 and len(np.unique(img.reshape(-1, 3), axis=0)) > 50


def test_cli_writes_a_png_for_the_demo_keyframe(nuscenes_demo_dir, tmp_path):
    spec = importlib.util.spec_from_file_location(
        'visualize_data', osp.join(REPO_ROOT, 'tools', 'visualize_data.py')
    )
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    (pkl,) = glob.glob(osp.join(nuscenes_demo_dir, '*.pkl'))
    (path,) = tool.main([pkl, '--out-dir', str(tmp_path), '--dpi', '40'])
    assert osp.basename(path) == '00000_ca9a282c9e77460f8360f564131a8af5.png'
    _png(path)
    with pytest.raises(SystemExit, match=r'indices \[3\] outside \[0, 1\)'):
        tool.main([pkl, '--out-dir', str(tmp_path), '--index', '3'])


def test_panoptic_bev_colours_things_by_track_id_and_stuff_by_class():
    from lags.datasets.visualization import (
        EMPTY_COLOR,
        bev_semantics,
        instance_colors,
        render_panoptic_sequence,
    )

    palette = [(10 * c, 0, 0) for c in range(18)]
    sem = np.full((4, 3, 2), 17, dtype=np.int64)
    inst = np.zeros_like(sem)
    sem[0, 0, 0] = 11  # stuff on the ground
    sem[1, 2, :] = 4  # a car two voxels high, id 7
    inst[1, 2, :] = 7
    img = bev_semantics(sem, palette, free_label=17, instances=inst)
    # BEV orientation: x up, y left -> voxel (i, j) at pixel row X-1-i, column Y-1-j
    assert tuple(img[3, 2]) == palette[11]
    assert tuple(img[2, 0]) == tuple(instance_colors([7])[0])
    assert tuple(img[0, 0]) == tuple(EMPTY_COLOR)
    # the same id keeps its colour in another frame and position
    inst2, sem2 = np.zeros_like(inst), np.full_like(sem, 17)
    sem2[3, 0, 0], inst2[3, 0, 0] = 4, 7
    assert tuple(bev_semantics(sem2, palette, 17, instances=inst2)[0, 2]) == tuple(instance_colors([7])[0])
    # another id of the same class, at the same place: another colour
    inst3 = np.where(inst == 7, 8, 0)
    other = tuple(bev_semantics(sem, palette, 17, instances=inst3)[2, 0])
    assert other != tuple(instance_colors([7])[0]) and other not in {tuple(c) for c in palette}
    with pytest.raises(ValueError, match='same, non-zero number of frames'):
        render_panoptic_sequence([('GT', [(sem, inst)]), ('pred', [])], palette, 17)


def _panoptic_clip(ids=(3, 4), free=17, car=4, road=11):
    """Two 5 x 4 x 2 frames: road under everything, two cars of ``ids`` that swap places."""
    frames = []
    for a, b in ((0, 3), (3, 0)):
        sem = np.full((5, 4, 2), free, dtype=np.int64)
        inst = np.zeros_like(sem)
        sem[:, :, 0] = road
        sem[1, a, 1], inst[1, a, 1] = car, ids[0]
        sem[3, b, 1], inst[3, b, 1] = car, ids[1]
        frames.append((sem, inst))
    return frames


def test_panoptic_sequence_grid_layout_and_colours():
    from lags.datasets.visualization import bev_semantics, render_panoptic_sequence

    palette = [(10 * c, 0, 200 - 10 * c) for c in range(18)]
    gt, pred = _panoptic_clip(), _panoptic_clip(ids=(3, 9))
    scale, gap = 3, 2
    img = render_panoptic_sequence([('GT', gt), ('LaGS', pred)], palette, 17, scale=scale, gap=gap)
    ph, pw = 5 * scale, 4 * scale
    n_rows, n_cols = 2, 2
    assert img.dtype == np.uint8 and img.shape[0] == n_rows * (ph + gap) + gap
    # panels are right-aligned after the title column: column c starts at W - (n_cols - c) * (pw + gap)
    width = img.shape[1]
    tops = [gap + r * (ph + gap) for r in range(n_rows)]
    lefts = [width - (n_cols - c) * (pw + gap) for c in range(n_cols)]
    for r, frames in enumerate((gt, pred)):
        for c, (sem, inst) in enumerate(frames):
            panel = img[tops[r] : tops[r] + ph, lefts[c] : lefts[c] + pw]
            np.testing.assert_array_equal(panel, bev_semantics(sem, palette, 17, scale=scale, instances=inst))
        # the row title is written left of the first panel, inside the row's band
        title = img[tops[r] : tops[r] + ph, : lefts[0] - gap]
        assert (title < 128).all(-1).any(), f'no title text in row {r}'
    # gaps between and around the panels are white
    panels = np.zeros(img.shape[:2], bool)
    for t in tops:
        for left in lefts:
            panels[t : t + ph, left : left + pw] = True
    right_part = np.zeros_like(panels)
    right_part[:, lefts[0] - gap :] = True
    assert (img[right_part & ~panels] == 255).all()
    assert lefts[0] - gap > 0  # there is a title column at all

    def colour(r, c, i, j):  # colour of voxel column (i, j) in panel (r, c) (x up, y left)
        return tuple(img[tops[r] + (5 - 1 - i) * scale, lefts[c] + (4 - 1 - j) * scale])

    # a track keeps its colour when it moves; two tracks differ; stuff under them keeps the palette
    assert colour(0, 0, 1, 0) == colour(0, 1, 1, 3)  # id 3
    assert colour(0, 0, 3, 3) == colour(0, 1, 3, 0)  # id 4
    assert colour(0, 0, 1, 0) != colour(0, 0, 3, 3)
    assert colour(0, 0, 0, 0) == colour(1, 1, 4, 2) == palette[11]
    # the same id has the same colour in both rows, another id (9 for 4) another one
    assert colour(1, 0, 1, 0) == colour(0, 0, 1, 0)
    assert colour(1, 0, 3, 3) != colour(0, 0, 3, 3)


# Distinct, saturated class colours (none is an instance colour, black text or the white background).
VIS_PALETTE = [(230, 20, 20), (20, 230, 20), (20, 20, 230), (230, 230, 20), (20, 230, 230)]
VIS_FREE = 4


def _count(img_rgb, color, tol=2):
    return int((np.abs(img_rgb.astype(int) - np.asarray(color)).max(-1) <= tol).sum())


def _vis_sample(n_cams=1, labels=True):
    sem = np.full((10, 10, 2), VIS_FREE, dtype=np.uint8)
    sem[:5, :5, 0] = 0  # class 0: one quadrant on the ground
    sem[5:, 5:, 1] = 1  # class 1 on top of the opposite quadrant
    sem[5:, 5:, 0] = 2  # class 2 under class 1: hidden in the BEV, listed in the legend
    inst = np.zeros(sem.shape, np.int32)
    inst[5:, 5:, 1] = 7
    mask = np.ones(sem.shape, np.uint8)
    mask[:, :, 0] = 0  # the camera sees only the upper layer
    return dict(
        images=[np.zeros((64, 112, 3), np.uint8)] * n_cams,
        cam_names=[f'CAM_{k}' for k in range(n_cams)],
        lidar2img=np.stack([LIDAR2IMG] * n_cams),
        boxes=np.zeros((0, 7)),
        box_colors=np.zeros((0, 3), np.uint8),
        title='scene-x | frame 0',
        labels=dict(semantics=sem, instances=inst, mask_camera=mask) if labels else None,
        occ_range=(-4.0, -4.0, -1.0, 4.0, 4.0, 0.6),
        palette=VIS_PALETTE,
        free_label=VIS_FREE,
        class_names=['zero', 'one', 'two', 'three', 'free'],
    )


def _render(sample, tmp_path, **kw):
    from lags.datasets.visualization import render_sample

    path = render_sample(sample, str(tmp_path / 'sample.png'), **kw)
    return cv2.cvtColor(_png(path), cv2.COLOR_BGR2RGB)


def test_render_sample_shows_bev_classes_ids_and_a_legend_of_present_classes(tmp_path):
    dpi = 72
    img = _render(_vis_sample(), tmp_path, bev_scale=4, dpi=dpi)
    # one camera: a 6 in wide figure, 3.6 in of camera row + 6 in of BEV row
    assert abs(img.shape[0] - 9.6 * dpi) <= 1 and abs(img.shape[1] - 6 * dpi) <= 1
    top0, top1, hidden, absent = (_count(img, VIS_PALETTE[c]) for c in range(4))
    id7 = _count(img, instance_colors([7])[0])
    # the visible classes fill a quadrant of the semantic BEV each (and a legend patch)
    assert top0 > 100 and top1 > 100 and id7 > 100
    # the hidden class only has its legend patch, an unused class nothing
    assert 0 < hidden < top1 / 4 and absent == 0
    assert _count(img, VIS_PALETTE[VIS_FREE]) == 0  # free is neither drawn nor listed
    # restricted to mask_camera: the ground layer (class 0 and the hidden class 2) is gone
    masked = _render(_vis_sample(), tmp_path, bev_scale=4, dpi=dpi, mask_key='mask_camera')
    assert _count(masked, VIS_PALETTE[0]) == 0 and _count(masked, VIS_PALETTE[2]) == 0
    assert _count(masked, VIS_PALETTE[1]) > 100 and _count(masked, instance_colors([7])[0]) > 100


def test_render_sample_layout_of_cameras_and_the_note_without_labels(tmp_path):
    dpi = 20
    # four cameras: 3 a row -> 2 camera rows; 18 in x (2 x 3.6 + 6) in
    img = _render(_vis_sample(n_cams=4), tmp_path, dpi=dpi)
    assert abs(img.shape[1] - 18 * dpi) <= 1 and abs(img.shape[0] - (2 * 3.6 + 6) * dpi) <= 1
    # no labels: one line of note (0.8 in) instead of the BEV row, and no class colours
    img = _render(_vis_sample(n_cams=2, labels=False), tmp_path, dpi=dpi)
    assert abs(img.shape[1] - 12 * dpi) <= 1 and abs(img.shape[0] - (3.6 + 0.8) * dpi) <= 1
    assert all(_count(img, c) == 0 for c in VIS_PALETTE)
