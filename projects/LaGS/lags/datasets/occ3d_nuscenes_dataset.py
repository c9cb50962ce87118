"""Occ3D-nuScenes with 4D panoptic labels: frames, training clips, and sequential test order."""

from __future__ import annotations

import copy
import os.path as osp
from collections.abc import Sequence

import numpy as np
import torch
from mmdet3d.datasets import Det3DDataset
from mmdet3d.registry import DATASETS
from mmdet3d.structures import LiDARInstance3DBoxes

from .file_io import load_info_file
from .occ3d_classes import (
    OCC3D_NUSCENES_CLASSES,
    OCC3D_NUSCENES_PALETTE,
    OCC3D_NUSCENES_THING_CLASSES,
    class_metainfo,
)
from .transforms.image_aug import AUG_SEED_KEY
from .transforms.loading_images import NUSCENES_CAMERA_NAMES

#: Per-sample keys the tracking pipeline needs (docs/data.md); infos without them are rejected.
TRACKING_KEYS: tuple[str, ...] = ('token', 'scene_token', 'frame_idx', 'ego2global', 'occ_path')

#: Seeds of ``clip_shared_aug`` are drawn in [0, CLIP_SEED_HIGH).
CLIP_SEED_HIGH = 2**31 - 1

#: The Occ3D grid, used where an info file's metainfo does not state its own.
OCC3D_GEOMETRY = dict(
    occ_range=[-40.0, -40.0, -1.0, 40.0, 40.0, 5.4], voxel_size=[0.4, 0.4, 0.4], grid_shape=[200, 200, 16]
)


@DATASETS.register_module()
class Occ3DPanopticNuScenesDataset(Det3DDataset):
    """Occ3D-nuScenes 4D panoptic occupancy (also reads the synthetic world).

    Info files: mmdet3d v2 (``metainfo`` + ``data_list``) with the tracking keys of docs/data.md
    (``scene_token``, ``frame_idx``, ``occ_path``, per-instance ``instance_id``), paths relative to
    ``data_root`` (+ ``data_prefix``: ``img``, ``pts``, ``occ``). ``bbox_3d`` is
    [x, y, z, l, w, h, yaw] in the LiDAR frame with (x, y, z) the box centre (mmdet3d's v2 nuScenes
    convention) and ``bbox_label_3d`` an Occ3D class index.

    Items:

    - training (``test_mode=False``): clips of ``num_frames`` consecutive frames of one scene,
      one item per valid clip start. ``num_frames == 1`` gives the pipeline's dict of one frame;
      ``num_frames > 1`` gives ``{'inputs': {k: stacked (T, ...) tensors}, 'data_samples': [T
      samples]}``, frame 0 flagged ``sequence_start``;
    - test: every frame once, scenes contiguous and in temporal order; ``sequence_start`` is True
      on the first frame of each scene. Use ``LaGSSceneSequentialSampler`` to keep scenes whole on
      one rank.

    ``metainfo`` holds ``classes``, ``thing_classes``, ``thing_class_ids``, ``free_label``,
    ``palette``, and ``occ_range`` / ``voxel_size`` / ``grid_shape`` (from the info file, else the
    Occ3D defaults).

    Args:
        num_frames: frames per training clip (1 for stage 1, 3 for stage 2).
        camera_names: cameras of the rig (stored in the metainfo for the pipeline).
        filter_empty_gt: drop frames without boxes (False: every frame has occupancy labels).
        clip_shared_aug: training: draw one seed per item (from numpy's global RNG, which mmengine
            seeds per worker) and give it to every frame of the clip as ``aug_seed``, so that
            ``LaGSImageAug`` draws the same augmentation for all frames (the release augments a
            stage-2 clip once). False: each frame draws its own.
        pad_sequence_start: training clips end at every frame of a scene: a clip that would begin
            before the scene's first frame repeats that frame (the same ``token``), as the release's
            multi-frame loader does (SGE's warm-up skips the repeats). False: only whole windows of
            ``num_frames`` frames.
        Other arguments: see mmdet3d ``Det3DDataset``.
    """

    METAINFO = dict(
        **class_metainfo(OCC3D_NUSCENES_CLASSES, OCC3D_NUSCENES_THING_CLASSES, OCC3D_NUSCENES_PALETTE),
        dataset='nuscenes',
    )
    DEFAULT_CAMERAS: tuple[str, ...] = NUSCENES_CAMERA_NAMES

    def __init__(
        self,
        data_root: str | None = None,
        ann_file: str = '',
        num_frames: int = 1,
        camera_names: Sequence[str] | None = None,
        data_prefix: dict | None = None,
        modality: dict | None = None,
        filter_empty_gt: bool = False,
        box_type_3d: str = 'LiDAR',
        clip_shared_aug: bool = False,
        pad_sequence_start: bool = False,
        **kwargs,
    ) -> None:
        if num_frames < 1:
            raise ValueError(f'num_frames must be >= 1, got {num_frames}')
        self.num_frames = num_frames
        self.clip_shared_aug = clip_shared_aug
        self.pad_sequence_start = pad_sequence_start
        self.camera_names = tuple(camera_names) if camera_names is not None else self.DEFAULT_CAMERAS
        self._clips: list[list[int]] = []
        self._scenes: list[list[int]] = []
        super().__init__(
            data_root=data_root,
            ann_file=ann_file,
            data_prefix=data_prefix if data_prefix is not None else dict(pts='', img='', occ=''),
            modality=modality if modality is not None else dict(use_camera=True, use_lidar=True),
            filter_empty_gt=filter_empty_gt,
            box_type_3d=box_type_3d,
            **kwargs,
        )

    # ------------------------------------------------------------------ loading
    def load_data_list(self) -> list[dict]:
        """The frames of the v2 info file (mmengine's loading, with every failure naming the file).

        Raises:
            FileNotFoundError / DataFileError: the info file is missing, or not a readable pickle
                (e.g. truncated); TypeError / KeyError: it is not a dict with ``metainfo`` and
                ``data_list`` (a list); each names ``ann_file``.
        """
        annotations = load_info_file(self.ann_file, backend_args=getattr(self, 'backend_args', None))
        if not isinstance(annotations, dict):
            raise TypeError(
                f'{self.ann_file}: an info file is a dict with metainfo and data_list, got '
                f'{type(annotations).__name__}'
            )
        missing = [k for k in ('metainfo', 'data_list') if k not in annotations]
        if missing:
            raise KeyError(f'{self.ann_file}: info file lacks {missing} (has {sorted(annotations)})')
        if not isinstance(annotations['data_list'], list):
            raise TypeError(
                f'{self.ann_file}: data_list must be a list, got {type(annotations["data_list"]).__name__}'
            )
        # The info file's metainfo does not override METAINFO or the constructor's metainfo.
        for key, value in annotations['metainfo'].items():
            self._metainfo.setdefault(key, value)
        data_list = [self.parse_data_info(raw) for raw in annotations['data_list']]
        for key, default in OCC3D_GEOMETRY.items():
            self._metainfo.setdefault(key, list(default))
        self._metainfo.setdefault('camera_names', list(self.camera_names))
        # scenes contiguous (in order of first appearance), frames in temporal order
        first_seen: dict[str, int] = {}
        for info in data_list:
            first_seen.setdefault(info['scene_token'], len(first_seen))
        data_list.sort(key=lambda i: (first_seen[i['scene_token']], i['frame_idx']))
        return data_list

    def parse_data_info(self, info: dict) -> dict:
        missing = [k for k in TRACKING_KEYS if k not in info]
        if missing:
            raise KeyError(
                f'{self.ann_file}: sample {info.get("token", "?")} lacks the tracking keys {missing}; '
                'create the infos with tools/create_data.py'
            )
        for j, inst in enumerate(info.get('instances', [])):
            if 'instance_id' not in inst:
                raise KeyError(f'{self.ann_file}: sample {info["token"]} instance {j} has no instance_id')
        info = super().parse_data_info(info)
        info['occ_path'] = osp.join(self.data_prefix.get('occ', ''), info['occ_path'])
        info['occ_range'] = self._metainfo.get('occ_range', OCC3D_GEOMETRY['occ_range'])
        info['voxel_size'] = self._metainfo.get('voxel_size', OCC3D_GEOMETRY['voxel_size'])
        return info

    def parse_ann_info(self, info: dict) -> dict:
        """Boxes of a frame: ``gt_bboxes_3d`` (9-dim with velocity), ``gt_labels_3d``, ``instance_ids``."""
        instances = info.get('instances', [])
        n = len(instances)
        boxes = np.zeros((n, 9), dtype=np.float32)
        labels = np.zeros(n, dtype=np.int64)
        ids = np.zeros(n, dtype=np.int64)
        for j, inst in enumerate(instances):
            boxes[j, :7] = inst['bbox_3d'][:7]
            velo = np.asarray(inst.get('velocity', [0.0, 0.0]), dtype=np.float32)[:2]
            boxes[j, 7:] = np.nan_to_num(velo)  # nuScenes has NaN velocities for single annotations
            labels[j] = self.label_mapping.get(inst['bbox_label_3d'], -1)
            ids[j] = inst['instance_id']
        keep = labels >= 0
        for label in labels[keep]:
            self.num_ins_per_cat[label] += 1
        # infos store the box centre; mmdet3d's boxes are bottom-centred (origin z = 0)
        gt = LiDARInstance3DBoxes(torch.from_numpy(boxes[keep]), box_dim=9, origin=(0.5, 0.5, 0.5))
        return dict(gt_bboxes_3d=gt, gt_labels_3d=labels[keep], instance_ids=ids[keep])

    # ------------------------------------------------------------------ indexing
    def full_init(self) -> None:
        if self._fully_initialized:
            return
        super().full_init()
        scenes: dict[str, list[tuple[int, int]]] = {}
        for i in range(super().__len__()):
            info = self.get_data_info(i)
            scenes.setdefault(info['scene_token'], []).append((i, int(info['frame_idx'])))
        self._scenes = [[i for i, _ in frames] for frames in scenes.values()]
        t = 1 if self.test_mode else self.num_frames
        clips = []
        pad = self.pad_sequence_start and not self.test_mode
        for frames in scenes.values():
            for k in range(-(t - 1) if pad else 0, len(frames) - t + 1):
                # a window starting before the scene repeats its first frame (pad_sequence_start)
                window = [frames[max(j, 0)] for j in range(k, k + t)]
                # consecutive frame indices only: a gap in a scene is not a clip
                if window[-1][1] - window[0][1] == t - 1 - max(-k, 0):
                    clips.append([i for i, _ in window])
        self._clips = clips

    def __len__(self) -> int:
        if not self._fully_initialized:
            self.full_init()
        return len(self._clips)

    @property
    def num_samples(self) -> int:
        """Number of frames (not clips)."""
        return super().__len__()

    def scene_groups(self) -> list[list[int]]:
        """Item indices of each scene in temporal order (test mode: one item per frame)."""
        if not self._fully_initialized:
            self.full_init()
        if not self.test_mode and self.num_frames > 1:
            raise RuntimeError('scene_groups() indexes frames; it is meant for test mode or num_frames == 1')
        return [list(s) for s in self._scenes]

    def clip_frames(self, index: int) -> list[int]:
        """Frame indices of item ``index``."""
        return list(self._clips[index])

    def prepare_data(self, index: int):
        frames = self._clips[index]
        first_of_scene = {s[0] for s in self._scenes}
        clip_seed = None
        if self.clip_shared_aug and not self.test_mode:
            clip_seed = int(np.random.randint(0, CLIP_SEED_HIGH))  # noqa: NPY002  (mmengine seeds it)
        out = []
        for k, f in enumerate(frames):
            info = self.get_data_info(f)
            if clip_seed is not None:
                info[AUG_SEED_KEY] = clip_seed
            info['sequence_start'] = (f in first_of_scene) if self.test_mode else (k == 0)
            info['box_type_3d'] = self.box_type_3d
            info['box_mode_3d'] = self.box_mode_3d
            if not self.test_mode and self.filter_empty_gt and len(info['ann_info']['gt_labels_3d']) == 0:
                return None
            item = self.pipeline(copy.copy(info))
            if item is None:
                return None
            out.append(item)
        if len(out) == 1:
            return out[0]
        return stack_clip(out)


def stack_clip(frames: list[dict]) -> dict:
    """Combine T packed frames: tensors of equal shape in ``inputs`` stacked to (T, ...), other
    inputs kept as lists; ``data_samples`` becomes the list of the T samples."""
    inputs = {}
    for key in frames[0]['inputs']:
        vals = [f['inputs'][key] for f in frames]
        same = all(isinstance(v, torch.Tensor) and v.shape == vals[0].shape for v in vals)
        inputs[key] = torch.stack(vals) if same else vals
    return {'inputs': inputs, 'data_samples': [f['data_samples'] for f in frames]}
