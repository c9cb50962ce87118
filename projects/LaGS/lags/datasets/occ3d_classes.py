"""Class tables of the Occ3D benchmarks (names, thing classes, colours).

These are dataset facts, not tunable constants: the indices are the values stored in Occ3D's
``labels.npz`` ``semantics`` arrays, and the thing classes are the ones docs/metrics.md tracks.
"""

from __future__ import annotations

#: Occ3D-nuScenes, 18 classes; index 17 is ``free``.
OCC3D_NUSCENES_CLASSES: tuple[str, ...] = (
    'others',
    'barrier',
    'bicycle',
    'bus',
    'car',
    'construction_vehicle',
    'motorcycle',
    'pedestrian',
    'traffic_cone',
    'trailer',
    'truck',
    'driveable_surface',
    'other_flat',
    'sidewalk',
    'terrain',
    'manmade',
    'vegetation',
    'free',
)
OCC3D_NUSCENES_THING_CLASSES: tuple[str, ...] = OCC3D_NUSCENES_CLASSES[1:11]
#: RGB colours (the usual Occ3D visualisation palette), one per class.
OCC3D_NUSCENES_PALETTE: tuple[tuple[int, int, int], ...] = (
    (0, 0, 0),
    (255, 120, 50),
    (255, 192, 203),
    (255, 255, 0),
    (0, 150, 245),
    (0, 255, 255),
    (200, 180, 0),
    (255, 0, 0),
    (255, 240, 150),
    (135, 60, 0),
    (160, 32, 240),
    (255, 0, 255),
    (139, 137, 137),
    (75, 0, 75),
    (150, 240, 80),
    (230, 230, 250),
    (0, 175, 0),
    (255, 255, 255),
)

#: Occ3D-Waymo as released with instances by TrackOcc, 16 classes; index 15 is ``free``.
OCC3D_WAYMO_CLASSES: tuple[str, ...] = (
    'general_object',
    'vehicle',
    'pedestrian',
    'sign',
    'cyclist',
    'traffic_light',
    'pole',
    'construction_cone',
    'bicycle',
    'motorcycle',
    'building',
    'vegetation',
    'tree_trunk',
    'road',
    'walkable',
    'free',
)
OCC3D_WAYMO_THING_CLASSES: tuple[str, ...] = ('vehicle', 'pedestrian', 'cyclist')
OCC3D_WAYMO_PALETTE: tuple[tuple[int, int, int], ...] = (
    (0, 0, 0),
    (0, 150, 245),
    (255, 0, 0),
    (255, 240, 150),
    (255, 192, 203),
    (255, 120, 50),
    (200, 180, 0),
    (255, 255, 0),
    (135, 60, 0),
    (160, 32, 240),
    (230, 230, 250),
    (0, 175, 0),
    (139, 69, 19),
    (255, 0, 255),
    (75, 0, 75),
    (255, 255, 255),
)

#: nuScenes category names (devkit ``category.name``) to Occ3D-nuScenes class names, for the
#: annotated (box) categories. Categories not listed have no box class.
NUSCENES_CATEGORY_TO_OCC3D: dict[str, str] = {
    'movable_object.barrier': 'barrier',
    'vehicle.bicycle': 'bicycle',
    'vehicle.bus.bendy': 'bus',
    'vehicle.bus.rigid': 'bus',
    'vehicle.car': 'car',
    'vehicle.construction': 'construction_vehicle',
    'vehicle.motorcycle': 'motorcycle',
    'human.pedestrian.adult': 'pedestrian',
    'human.pedestrian.child': 'pedestrian',
    'human.pedestrian.construction_worker': 'pedestrian',
    'human.pedestrian.police_officer': 'pedestrian',
    'movable_object.trafficcone': 'traffic_cone',
    'vehicle.trailer': 'trailer',
    'vehicle.truck': 'truck',
}

#: mmdet3d's 10 nuScenes detection classes in its label order (``bbox_label_3d`` of mmdet3d's own
#: v2 infos, e.g. the demo sample), used to read such infos.
MMDET3D_NUSCENES_DET_CLASSES: tuple[str, ...] = (
    'car',
    'truck',
    'trailer',
    'bus',
    'construction_vehicle',
    'bicycle',
    'motorcycle',
    'pedestrian',
    'traffic_cone',
    'barrier',
)


def class_metainfo(
    classes: tuple[str, ...], thing_classes: tuple[str, ...], palette: tuple[tuple[int, int, int], ...]
) -> dict:
    """Build the ``metainfo`` class entries shared by info files and datasets.

    Returns a dict with ``classes``, ``thing_classes`` (names), ``thing_class_ids`` (indices into
    ``classes``), ``free_label`` (index of ``free``) and ``palette``.
    """
    if len(palette) != len(classes):
        raise ValueError(f'palette has {len(palette)} colours for {len(classes)} classes')
    unknown = [c for c in thing_classes if c not in classes]
    if unknown:
        raise ValueError(f'thing classes {unknown} are not in classes {classes}')
    return dict(
        classes=list(classes),
        thing_classes=list(thing_classes),
        thing_class_ids=[classes.index(c) for c in thing_classes],
        free_label=classes.index('free'),
        palette=[list(p) for p in palette],
    )
