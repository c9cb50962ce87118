"""Looking at data: camera images with projected GT boxes and bird's-eye views of the labels.

Used by ``tools/visualize_data.py``. Everything is plain numpy + OpenCV drawing on RGB uint8
arrays, composed into one PNG with matplotlib's Agg backend (no display needed). Box corners come
from mmdet3d's ``LiDARInstance3DBoxes``; the line drawing is ours because mmdet3d's
``Det3DLocalVisualizer`` drops or mirrors boxes that cross a camera's image plane, while here every
edge is clipped at a near plane in 3D before it is projected, so boxes beside or behind the car
draw correctly.

Bird's-eye views (BEV) look down the z axis with x (forward) up and y (left) to the left: voxel
column ``(i, j)`` of an ``(X, Y, Z)`` grid is pixel ``(row, col) = (X - 1 - i, Y - 1 - j)`` (times
``scale``). A column shows its top-most labelled voxel.
"""

from __future__ import annotations

import colorsys
import os
import os.path as osp
from collections.abc import Sequence

import cv2
import numpy as np

from .file_io import load_npz
from .occ3d_classes import OCC3D_NUSCENES_CLASSES, OCC3D_NUSCENES_PALETTE

#: The 12 edges of a box in mmdet3d's corner order (x0y0z0, x0y0z1, x0y1z1, x0y1z0, x1y0z0, ...;
#: x1 is the front).
BOX_EDGES: tuple[tuple[int, int], ...] = (
    (0, 1), (1, 2), (2, 3), (3, 0),
    (4, 5), (5, 6), (6, 7), (7, 4),
    (0, 4), (1, 5), (2, 6), (3, 7),
)  # fmt: skip
#: Diagonals of the front face, drawn to show the heading.
FRONT_CROSS: tuple[tuple[int, int], ...] = ((4, 6), (5, 7))
#: Colour of classes without a palette entry (e.g. an ignore label) and of unknown box classes.
UNKNOWN_COLOR: tuple[int, int, int] = (128, 128, 128)
#: Background of empty BEV columns.
EMPTY_COLOR: tuple[int, int, int] = (255, 255, 255)


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """(M, >=7) [x, y, z, l, w, h, yaw] boxes, (x, y, z) the gravity centre -> (M, 8, 3) corners
    in mmdet3d's order (see :data:`BOX_EDGES`), metres."""
    import torch
    from mmdet3d.structures import LiDARInstance3DBoxes

    boxes = np.asarray(boxes, dtype=np.float64)
    if boxes.ndim != 2 or boxes.shape[1] < 7:
        raise ValueError(f'boxes must be (M, 7) [x, y, z, l, w, h, yaw], got shape {boxes.shape}')
    if len(boxes) == 0:
        return np.zeros((0, 8, 3))
    b = LiDARInstance3DBoxes(torch.from_numpy(boxes[:, :7]), box_dim=7, origin=(0.5, 0.5, 0.5))
    return b.corners.double().numpy()


def project_points(points: np.ndarray, lidar2img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project (N, 3) LiDAR points with a (4, 4) ``lidar2img``: pixels (N, 2) (u right, v down,
    pixel centres at integers) and depths (N,) in metres (<= 0: behind the camera)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    lidar2img = np.asarray(lidar2img, dtype=np.float64)
    if lidar2img.shape != (4, 4):
        raise ValueError(f'lidar2img must be (4, 4), got shape {lidar2img.shape}')
    hom = points @ lidar2img[:3, :3].T + lidar2img[:3, 3]
    depth = hom[:, 2]
    with np.errstate(divide='ignore', invalid='ignore'):
        uv = hom[:, :2] / depth[:, None]
    return uv, depth


def instance_colors(ids: Sequence[int] | np.ndarray) -> np.ndarray:
    """A fixed RGB colour per instance id, (N, 3) uint8: hues spread by the golden ratio, so the
    same id has the same colour in every panel and frame and neighbouring ids differ."""
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    golden = (np.sqrt(5.0) - 1.0) / 2.0
    out = np.zeros((len(ids), 3), dtype=np.uint8)
    for k, i in enumerate(ids.tolist()):
        hue = (i * golden) % 1.0
        out[k] = np.round(np.array(colorsys.hsv_to_rgb(hue, 0.8, 0.95)) * 255)
    return out


def draw_boxes_on_image(
    img: np.ndarray,
    boxes: np.ndarray,
    lidar2img: np.ndarray,
    colors: np.ndarray | Sequence[Sequence[int]],
    thickness: int = 2,
    near: float = 0.1,
) -> np.ndarray:
    """Draw 3D boxes as wireframes (12 edges + a cross on the front face) on a copy of ``img``.

    Args:
        img: (H, W, 3) uint8 image (any channel order; ``colors`` use the same).
        boxes: (M, 7) LiDAR boxes [x, y, z, l, w, h, yaw], gravity centre.
        lidar2img: (4, 4) LiDAR -> pixel (``cam2img @ lidar2cam``, with augmentation if any).
        colors: (M, 3) colour per box.
        thickness: line width in pixels.
        near: depth (m) at which edges are clipped; parts behind it are not drawn.

    Returns:
        (H, W, 3) uint8 image with the boxes drawn.
    """
    out = np.ascontiguousarray(np.asarray(img, dtype=np.uint8).copy())
    if out.ndim != 3 or out.shape[2] != 3:
        raise ValueError(f'img must be (H, W, 3), got shape {out.shape}')
    corners = box_corners(boxes)
    colors = np.asarray(colors, dtype=np.int64).reshape(-1, 3)
    if len(colors) != len(corners):
        raise ValueError(f'{len(colors)} colours for {len(corners)} boxes')
    m = np.asarray(lidar2img, dtype=np.float64)
    h, w = out.shape[:2]
    for box, color in zip(corners, colors):
        depth = box @ m[2, :3] + m[2, 3]
        for a, b in BOX_EDGES + FRONT_CROSS:
            pa, pb, da, db = box[a], box[b], depth[a], depth[b]
            if da < near and db < near:
                continue
            # clip the edge at the near plane (depth is affine along the edge)
            if da < near:
                pa = pa + (near - da) / (db - da) * (pb - pa)
            elif db < near:
                pb = pb + (near - db) / (da - db) * (pa - pb)
            uv, _ = project_points(np.stack([pa, pb]), m)
            p1, p2 = (tuple(int(v) for v in np.round(np.clip(p, -1e8, 1e8))) for p in uv)
            ok, q1, q2 = cv2.clipLine((0, 0, w, h), p1, p2)
            if ok:
                cv2.line(out, q1, q2, tuple(int(c) for c in color), thickness, cv2.LINE_AA)
    return out


def _top_down(values: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Value of the top-most valid voxel per (x, y) column and whether there is one: (X, Y) each."""
    z = values.shape[2]
    top = z - 1 - np.argmax(valid[:, :, ::-1], axis=2)
    any_valid = valid.any(axis=2)
    return np.take_along_axis(values, top[:, :, None], axis=2)[:, :, 0], any_valid


def _to_bev_image(colors: np.ndarray, scale: int) -> np.ndarray:
    img = colors[::-1, ::-1]  # x up, y left
    if scale > 1:
        img = np.repeat(np.repeat(img, scale, axis=0), scale, axis=1)
    return np.ascontiguousarray(img)


def bev_semantics(
    semantics: np.ndarray,
    palette: Sequence[Sequence[int]],
    free_label: int,
    mask: np.ndarray | None = None,
    scale: int = 1,
    instances: np.ndarray | None = None,
) -> np.ndarray:
    """BEV of an (X, Y, Z) class grid, or of a panoptic one with ``instances``: (X * scale, Y * scale,
    3) uint8 RGB.

    Each column takes the palette colour of its top-most voxel that is not ``free_label`` (and
    inside ``mask`` when given); empty columns are :data:`EMPTY_COLOR`, classes beyond the
    palette :data:`UNKNOWN_COLOR`. With the (X, Y, Z) track ids ``instances``, a column whose top
    voxel is a thing (id > 0) takes the :func:`instance_colors` colour of its id instead, so an
    object keeps its colour over time.
    """
    semantics = np.asarray(semantics)
    if semantics.ndim != 3:
        raise ValueError(f'semantics must be (X, Y, Z), got shape {semantics.shape}')
    if instances is not None:
        instances = np.asarray(instances)
        if semantics.shape != instances.shape:
            raise ValueError(
                f'semantics {semantics.shape} and instances {instances.shape} must be equal (X, Y, Z)'
            )
    valid = semantics != free_label
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != semantics.shape:
            raise ValueError(f'mask has shape {mask.shape}, semantics {semantics.shape}')
        valid &= mask.astype(bool)
    top, any_valid = _top_down(semantics.astype(np.int64), valid)
    lut = np.array(list(palette) + [UNKNOWN_COLOR], dtype=np.uint8)
    idx = np.where((top >= 0) & (top < len(palette)), top, len(palette))
    colors = np.where(any_valid[..., None], lut[idx], np.array(EMPTY_COLOR, dtype=np.uint8)).astype(np.uint8)
    if instances is not None:
        top_inst, _ = _top_down(instances.astype(np.int64), valid)
        things = any_valid & (top_inst > 0)
        ids = np.unique(top_inst[things])
        if len(ids):
            colors[things] = instance_colors(ids)[np.searchsorted(ids, top_inst[things])]
    return _to_bev_image(colors, scale)


def bev_instances(instances: np.ndarray, mask: np.ndarray | None = None, scale: int = 1) -> np.ndarray:
    """BEV of an (X, Y, Z) instance-id grid (0 = none): (X * scale, Y * scale, 3) uint8 RGB, each
    column the :func:`instance_colors` colour of its top-most voxel with an id."""
    instances = np.asarray(instances)
    if instances.ndim != 3:
        raise ValueError(f'instances must be (X, Y, Z), got shape {instances.shape}')
    valid = instances > 0
    if mask is not None:
        valid &= mask.astype(bool)
    top, any_valid = _top_down(instances.astype(np.int64), valid)
    colors = np.empty(top.shape + (3,), dtype=np.uint8)
    colors[:] = EMPTY_COLOR
    ids = np.unique(top[any_valid])
    if len(ids):
        lut = instance_colors(ids)
        colors[any_valid] = lut[np.searchsorted(ids, top[any_valid])]
    return _to_bev_image(colors, scale)


def bev_pixels(
    points_xy: np.ndarray, occ_range: Sequence[float], grid_shape: Sequence[int], scale: int
) -> np.ndarray:
    """Metric (N, 2) x, y -> BEV pixel coordinates (N, 2) (u = column, v = row), matching
    :func:`bev_semantics` (pixel centres at integers)."""
    pts = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
    size_x = (occ_range[3] - occ_range[0]) / grid_shape[0]
    size_y = (occ_range[4] - occ_range[1]) / grid_shape[1]
    row = (occ_range[3] - pts[:, 0]) / size_x * scale - 0.5
    col = (occ_range[4] - pts[:, 1]) / size_y * scale - 0.5
    return np.stack([col, row], axis=1)


def draw_boxes_on_bev(
    bev: np.ndarray,
    boxes: np.ndarray,
    colors: np.ndarray | Sequence[Sequence[int]],
    occ_range: Sequence[float],
    grid_shape: Sequence[int],
    scale: int,
    thickness: int = 1,
) -> np.ndarray:
    """Box footprints (and a heading line to the front) on a copy of a BEV image."""
    out = np.ascontiguousarray(bev.copy())
    corners = box_corners(boxes)
    colors = np.asarray(colors, dtype=np.int64).reshape(-1, 3)
    for box, color in zip(corners, colors):
        foot = bev_pixels(box[[0, 3, 7, 4], :2], occ_range, grid_shape, scale)
        centre = bev_pixels(box[:, :2].mean(0, keepdims=True), occ_range, grid_shape, scale)[0]
        front = bev_pixels(box[[4, 7], :2].mean(0, keepdims=True), occ_range, grid_shape, scale)[0]
        c = tuple(int(v) for v in color)
        cv2.polylines(out, [np.round(foot).astype(np.int32)], True, c, thickness, cv2.LINE_AA)
        cv2.line(out, tuple(np.round(centre).astype(int)), tuple(np.round(front).astype(int)), c, thickness)
    return out


# ---------------------------------------------------------------------------- samples from infos
def _class_names(metainfo: dict) -> list[str] | None:
    if 'classes' in metainfo:
        return list(metainfo['classes'])
    cats = metainfo.get('categories')
    if cats:
        names = [''] * (max(cats.values()) + 1)
        for n, i in cats.items():
            if i >= 0:
                names[i] = n
        return names
    return None


def load_sample(info: dict, data_root: str, metainfo: dict, cameras: Sequence[str] | None = None) -> dict:
    """Everything :func:`render_sample` needs from one v2 info entry.

    Args:
        info: a ``data_list`` entry (``images`` with ``img_path`` / ``cam2img`` / ``lidar2cam``,
            ``instances`` with ``bbox_3d`` (gravity centre) / ``bbox_label_3d`` / optional
            ``instance_id``, optional ``occ_path``).
        data_root: folder the info's paths are relative to.
        metainfo: the info file's metainfo (``classes`` / ``palette`` / ``free_label`` /
            ``occ_range`` or mmdet3d's ``categories``).
        cameras: cameras to show (default: all of ``info['images']`` with an image).

    Returns:
        dict with ``images`` (list of (H, W, 3) uint8 RGB), ``cam_names``, ``lidar2img`` (N, 4, 4),
        ``boxes`` (M, 7), ``box_labels`` (M,), ``box_ids`` (M,) or None, ``box_colors`` (M, 3),
        ``class_names``, ``palette``, ``free_label``, ``occ_range``, ``labels`` (the labels.npz
        arrays or None), ``title``.
    """
    where = f'sample {info.get("token", info.get("sample_idx", "?"))}'
    images_info = info.get('images')
    if not images_info:
        raise KeyError(f"{where}: the info has no 'images'")
    cams = list(cameras) if cameras else [c for c, v in images_info.items() if v.get('img_path')]
    images, mats = [], []
    for cam in cams:
        if cam not in images_info:
            raise KeyError(f'{where}: camera {cam!r} not in images (has {sorted(images_info)})')
        ci = images_info[cam]
        path = osp.join(data_root, ci['img_path'])
        img = cv2.imread(path, cv2.IMREAD_COLOR)
        if img is None:
            raise FileNotFoundError(f'{where}: cannot read image {path}')
        images.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
        k = np.eye(4)
        cam2img = np.asarray(ci['cam2img'], dtype=np.float64)
        k[: cam2img.shape[0], : cam2img.shape[1]] = cam2img
        l2c = np.eye(4)
        lidar2cam = np.asarray(ci['lidar2cam'], dtype=np.float64)
        l2c[: lidar2cam.shape[0], : lidar2cam.shape[1]] = lidar2cam
        mats.append(k @ l2c)
    insts = info.get('instances', [])
    boxes = np.asarray([i['bbox_3d'][:7] for i in insts], dtype=np.float64).reshape(-1, 7)
    labels = np.asarray([i.get('bbox_label_3d', -1) for i in insts], dtype=np.int64)
    ids = (
        np.asarray([i['instance_id'] for i in insts], dtype=np.int64)
        if all('instance_id' in i for i in insts)
        else None
    )
    names = _class_names(metainfo)
    palette = metainfo.get('palette')
    if ids is not None and len(ids):
        box_colors = instance_colors(ids)  # the same colours as the instance BEV
    else:
        box_colors = np.array([_label_color(int(c), names, palette) for c in labels], dtype=np.uint8).reshape(
            -1, 3
        )
    labels_npz = None
    if info.get('occ_path'):
        path = osp.join(data_root, info['occ_path'])
        if not osp.isfile(path):
            raise FileNotFoundError(f'{where}: occupancy labels not found: {path}')
        labels_npz = load_npz(path, what=f'{where}: occupancy labels')
    title = ' | '.join(
        str(v)
        for v in (
            info.get('scene_name'),
            f'frame {info["frame_idx"]}' if 'frame_idx' in info else None,
            info.get('token'),
        )
        if v is not None
    )
    return dict(
        images=images,
        cam_names=cams,
        lidar2img=np.stack(mats),
        boxes=boxes,
        box_labels=labels,
        box_ids=ids,
        box_colors=box_colors,
        class_names=names,
        palette=palette,
        free_label=metainfo.get('free_label', len(palette) - 1 if palette else None),
        occ_range=metainfo.get('occ_range'),
        labels=labels_npz,
        title=title,
    )


def _label_color(label: int, names: list[str] | None, palette) -> tuple[int, int, int]:
    if palette is not None and 0 <= label < len(palette):
        return tuple(palette[label])
    if names is not None and 0 <= label < len(names) and names[label] in OCC3D_NUSCENES_CLASSES:
        return OCC3D_NUSCENES_PALETTE[OCC3D_NUSCENES_CLASSES.index(names[label])]
    return UNKNOWN_COLOR


def render_sample(
    sample: dict, out_path: str, bev_scale: int = 4, mask_key: str | None = None, dpi: int = 100
) -> str:
    """Write one PNG: the cameras with their boxes (3 a row), then the semantic and instance BEVs
    (with box footprints) or, without labels, a note saying so.

    Args:
        sample: :func:`load_sample`'s dict.
        out_path: PNG path (folders are created).
        bev_scale: BEV pixels per voxel.
        mask_key: a labels.npz mask (e.g. ``'mask_camera'``) restricting the BEVs, or None.
        dpi: figure resolution.

    Returns:
        ``out_path``.
    """
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    n = len(sample['images'])
    ncols = min(3, n)
    cam_rows = -(-n // ncols)
    labels = sample['labels']
    has_bev = labels is not None and 'semantics' in labels and sample['occ_range'] is not None
    bev_h = 6.0 if has_bev else 0.8  # inches: the BEV row, or one line of note
    fig = Figure(figsize=(6 * ncols, 3.6 * cam_rows + bev_h), dpi=dpi)
    gs = fig.add_gridspec(cam_rows + 1, ncols, height_ratios=[3.6] * cam_rows + [bev_h])
    for k, (img, name, m) in enumerate(zip(sample['images'], sample['cam_names'], sample['lidar2img'])):
        thick = max(1, round(img.shape[1] / 500))
        drawn = draw_boxes_on_image(img, sample['boxes'], m, sample['box_colors'], thickness=thick)
        ax = fig.add_subplot(gs[k // ncols, k % ncols])
        ax.imshow(drawn)
        ax.set_title(name, fontsize=10)
        ax.axis('off')
    title = f'{sample["title"]}  ({len(sample["boxes"])} boxes)'
    fig.suptitle(title, fontsize=12)
    if not has_bev:
        ax = fig.add_subplot(gs[cam_rows, :])
        ax.axis('off')
        ax.text(
            0.5,
            0.5,
            "no occupancy labels (no occ_path): bird's-eye views skipped",
            ha='center',
            va='center',
            fontsize=14,
        )
    else:
        sem = labels['semantics']
        mask = labels[mask_key].astype(bool) if mask_key else None
        grid = sem.shape
        palette = sample['palette'] or OCC3D_NUSCENES_PALETTE
        sem_img = bev_semantics(sem, palette, sample['free_label'], mask, bev_scale)
        panels = [('semantics (top voxel)' + (f', {mask_key}' if mask_key else ''), sem_img)]
        if 'instances' in labels:
            inst_img = bev_instances(labels['instances'], mask, bev_scale)
            inst_img = draw_boxes_on_bev(
                inst_img, sample['boxes'], sample['box_colors'], sample['occ_range'], grid, bev_scale
            )
            n_ids = len(np.unique(labels['instances'][labels['instances'] > 0]))
            panels.append((f'instance ids ({n_ids}) + GT box footprints', inst_img))
        # BEV row: semantics | legend | instances
        sub = gs[cam_rows, :].subgridspec(1, 3, width_ratios=[1, 0.4, 1])
        for p, (name, img) in zip((0, 2), panels):
            ax = fig.add_subplot(sub[0, p])
            ax.imshow(img, interpolation='nearest')
            ax.set_title(f'{name}  (x up, y left)', fontsize=10)
            ax.axis('off')
        present = np.unique(sem[(sem != sample['free_label']) & (mask if mask is not None else True)])
        names = sample['class_names'] or [str(i) for i in range(len(palette))]
        handles = [
            Patch(color=np.asarray(palette[c]) / 255.0, label=names[c] if c < len(names) else str(c))
            for c in present.tolist()
            if 0 <= c < len(palette)
        ]
        ax = fig.add_subplot(sub[0, 1])
        ax.axis('off')
        if handles:
            ax.legend(handles=handles, loc='center', fontsize=9, title='classes')
    os.makedirs(osp.dirname(osp.abspath(out_path)), exist_ok=True)
    fig.savefig(out_path)
    return out_path


__all__ = [
    'BOX_EDGES',
    'bev_instances',
    'bev_pixels',
    'bev_semantics',
    'box_corners',
    'draw_boxes_on_bev',
    'draw_boxes_on_image',
    'instance_colors',
    'load_sample',
    'project_points',
    'render_sample',
]


def render_panoptic_sequence(
    rows: Sequence[tuple[str, Sequence[tuple[np.ndarray, np.ndarray]]]],
    palette: Sequence[Sequence[int]],
    free_label: int,
    scale: int = 4,
    gap: int = 4,
) -> np.ndarray:
    """A grid of panoptic BEVs: one row per source (e.g. GT, LaGS, Per-Frame), one column per frame.

    Args:
        rows: (title, frames) with frames a sequence of (semantics, instances) (X, Y, Z) grids; all
            rows have the same number of frames.
        palette / free_label: the dataset's class colours and free label.
        scale: pixels per voxel; gap: white pixels between panels.

    Returns:
        (H, W, 3) uint8 RGB image with the row titles written at the left.
    """
    if not rows or len({len(frames) for _, frames in rows}) != 1:
        raise ValueError('render_panoptic_sequence needs rows with the same, non-zero number of frames')
    panels = [
        [bev_semantics(s, palette, free_label, scale=scale, instances=i) for s, i in frames]
        for _, frames in rows
    ]
    ph, pw = panels[0][0].shape[:2]
    title_w = 110
    height = len(rows) * (ph + gap) + gap
    width = title_w + len(panels[0]) * (pw + gap) + gap
    canvas = np.full((height, width, 3), 255, dtype=np.uint8)
    for r, ((title, _), row) in enumerate(zip(rows, panels)):
        y = gap + r * (ph + gap)
        cv2.putText(
            canvas, title, (4, y + ph // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA
        )
        for c, panel in enumerate(row):
            x = title_w + gap + c * (pw + gap)
            canvas[y : y + ph, x : x + pw] = panel
    return canvas
