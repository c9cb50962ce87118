"""AB3DMOT on boxes fitted to the predicted instances (Weng et al., IROS 2020), from its paper.

* a 3D box (x, y, z, l, w, h, yaw) is fitted to each instance's voxels in the global frame (centre
  and extents along the principal horizontal axis of the voxel centres, :func:`fit_box`);
* every track carries a constant-velocity Kalman filter (plain numpy) over
  (x, y, z, yaw, l, w, h, vx, vy, vz), one step per frame;
* predicted tracks and detections are matched by the Hungarian algorithm on 3D IoU (mmdet3d's
  ``LiDARInstance3DBoxes.overlaps``) or on 3D GIoU, above ``match_thr``;
* birth and death: a track is reported once it has ``min_hits`` matches (or during the first
  ``min_hits`` frames of a sequence) and dropped after more than ``max_age`` unmatched frames; while
  unmatched it coasts on its prediction, which is what bridges an occlusion.

The track id is mapped back to the voxels of the matched instance.
"""

from __future__ import annotations

import numpy as np
import torch
from mmdet3d.registry import MODELS
from mmdet3d.structures import LiDARInstance3DBoxes
from scipy.spatial import ConvexHull, QhullError

from .base import AssocFrame, LaGSAssociator, match, transform, voxel_centres

#: Box parameters (x, y, z, l, w, h, yaw) measured per instance.
BOX_DIM = 7
#: Kalman state: the box plus (vx, vy, vz) metres per frame step.
STATE_DIM = 10
#: Box tensors are centred at their gravity centre.
GRAVITY_ORIGIN = (0.5, 0.5, 0.5)


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Angles (radians) into [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


def fit_box(points: np.ndarray, voxel_size: np.ndarray) -> np.ndarray:
    """(7,) box [x, y, z, l, w, h, yaw] (metres, radians) around (N, 3) voxel centres.

    The yaw is the principal axis of the centres' horizontal spread (in [-pi/2, pi/2): a box has no
    front); l / w / h are the extents along it, across it and vertically, plus one voxel (the
    centres lie half a voxel inside the occupied space).
    """
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise ValueError(f'fit_box needs (N >= 1, 3) points, got {points.shape}')
    xy = points[:, :2] - points[:, :2].mean(0)
    yaw = 0.0
    if len(points) > 1:
        cov = xy.T @ xy
        vals, vecs = np.linalg.eigh(cov)
        if vals[1] > vals[0] * (1 + 1e-9):  # a round footprint has no principal axis: keep yaw 0
            axis = vecs[:, 1]
            yaw = float(np.arctan2(axis[1], axis[0]))
    yaw = float((yaw + np.pi / 2) % np.pi - np.pi / 2)  # period pi: a box has no front
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.stack([xy[:, 0] * c + xy[:, 1] * s, -xy[:, 0] * s + xy[:, 1] * c], 1)
    lo, hi = local.min(0), local.max(0)
    mid = (lo + hi) / 2
    centre_xy = points[:, :2].mean(0) + np.array([mid[0] * c - mid[1] * s, mid[0] * s + mid[1] * c])
    z_lo, z_hi = points[:, 2].min(), points[:, 2].max()
    # A footprint along a diagonal gains the voxel's diagonal extent; the axis-aligned edge is a fair
    # approximation at the voxel scale.
    edge = float(np.mean(voxel_size[:2]))
    return np.array(
        [
            centre_xy[0],
            centre_xy[1],
            (z_lo + z_hi) / 2,
            hi[0] - lo[0] + edge,
            hi[1] - lo[1] + edge,
            z_hi - z_lo + voxel_size[2],
            yaw,
        ]
    )


def _boxes(boxes: np.ndarray, offset: np.ndarray) -> LiDARInstance3DBoxes:
    """(N, 7) global boxes -> mmdet3d boxes shifted by ``-offset`` (float32 keeps centimetres)."""
    shifted = boxes.copy()
    shifted[:, :3] -= offset
    return LiDARInstance3DBoxes(torch.as_tensor(shifted, dtype=torch.float32), origin=GRAVITY_ORIGIN)


def _bev_hull_area(corners: np.ndarray) -> float:
    try:
        return float(ConvexHull(corners).volume)  # the 2-D "volume" is the area
    except QhullError:
        return 0.0


def box_iou_3d(a: np.ndarray, b: np.ndarray, giou: bool = False) -> np.ndarray:
    """(N, 7), (M, 7) boxes [x, y, z, l, w, h, yaw] -> (N, M) 3D IoU, or 3D GIoU in [-1, 1].

    IoU is mmdet3d's rotated-box overlap. GIoU (as in AB3DMOT's option) subtracts the share of the
    enclosing volume not in the union; the enclosing volume is the convex hull of both footprints
    times the joint height range.
    """
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    offset = a[:, :3].mean(0)
    ba, bb = _boxes(a, offset), _boxes(b, offset)
    iou = LiDARInstance3DBoxes.overlaps(ba, bb, mode='iou').double().numpy()
    if not giou:
        return iou
    vol_a = np.prod(a[:, 3:6], 1)[:, None]
    vol_b = np.prod(b[:, 3:6], 1)[None]
    inter = iou * (vol_a + vol_b) / (1.0 + iou)  # from iou = I / (A + B - I)
    union = vol_a + vol_b - inter
    ca, cb = ba.corners.double().numpy(), bb.corners.double().numpy()
    out = np.empty_like(iou)
    for i in range(len(a)):
        for j in range(len(b)):
            area = _bev_hull_area(np.concatenate([ca[i, :, :2], cb[j, :, :2]]))
            z = np.concatenate([ca[i, :, 2], cb[j, :, 2]])
            hull = area * (z.max() - z.min())
            out[i, j] = iou[i, j] - (hull - union[i, j]) / hull if hull > 0 else iou[i, j]
    return out


class ConstantVelocityKalman:
    """Kalman filter over (x, y, z, yaw, l, w, h, vx, vy, vz), one step per frame (AB3DMOT's model).

    Args:
        box: (7,) first measurement [x, y, z, l, w, h, yaw].
        init_var / init_vel_var: initial variance of the measured / velocity states.
        process_var / process_vel_var: process noise of the measured / velocity states.
        meas_var: measurement noise.
    """

    def __init__(
        self,
        box: np.ndarray,
        init_var: float,
        init_vel_var: float,
        process_var: float,
        process_vel_var: float,
        meas_var: float,
    ) -> None:
        self.x = np.zeros(STATE_DIM)
        self.x[:BOX_DIM] = _to_state(box)
        self.P = np.diag([init_var] * BOX_DIM + [init_vel_var] * (STATE_DIM - BOX_DIM))
        self.Q = np.diag([process_var] * BOX_DIM + [process_vel_var] * (STATE_DIM - BOX_DIM))
        self.R = np.eye(BOX_DIM) * meas_var
        self.F = np.eye(STATE_DIM)
        self.F[0, 7] = self.F[1, 8] = self.F[2, 9] = 1.0  # position += velocity per step
        self.H = np.eye(BOX_DIM, STATE_DIM)

    def predict(self) -> None:
        self.x = self.F @ self.x
        self.x[3] = wrap_angle(self.x[3])
        self.P = self.F @ self.P @ self.F.T + self.Q

    def update(self, box: np.ndarray) -> None:
        z = _to_state(box)
        # Orientation correction (AB3DMOT): a box is the same box turned by pi, take the nearer yaw.
        diff = wrap_angle(z[3] - self.x[3])
        if abs(diff) > np.pi / 2:
            diff = wrap_angle(diff + np.pi)
        innovation = z - self.H @ self.x
        innovation[3] = diff
        S = self.H @ self.P @ self.H.T + self.R
        K = np.linalg.solve(S, self.H @ self.P).T
        self.x = self.x + K @ innovation
        self.x[3] = wrap_angle(self.x[3])
        self.P = (np.eye(STATE_DIM) - K @ self.H) @ self.P

    @property
    def box(self) -> np.ndarray:
        """(7,) the current estimate as [x, y, z, l, w, h, yaw]."""
        x = self.x
        return np.array([x[0], x[1], x[2], x[4], x[5], x[6], x[3]])


def _to_state(box: np.ndarray) -> np.ndarray:
    """[x, y, z, l, w, h, yaw] -> [x, y, z, yaw, l, w, h] (the state's order)."""
    return np.array([box[0], box[1], box[2], box[6], box[3], box[4], box[5]], dtype=np.float64)


@MODELS.register_module()
class LaGSAB3DMOTAssociator(LaGSAssociator):
    """AB3DMOT: Kalman-filtered 3D boxes in the global frame, Hungarian on 3D IoU / GIoU.

    Args:
        grid: the voxel grid.
        match_thr: minimum IoU (or GIoU) of a match (AB3DMOT: IoU 0.01 / GIoU -0.5 on nuScenes).
        use_giou: match on GIoU instead of IoU.
        min_hits: matches before a track is reported (AB3DMOT: 1 on nuScenes here, 3 on KITTI).
        max_age: unmatched frames a track coasts before it is dropped (AB3DMOT: 2).
        same_class: match only instances of the track's class (AB3DMOT tracks each class apart).
        init_var / init_vel_var / process_var / process_vel_var / meas_var: Kalman noises
            (AB3DMOT: 10 / 1e4 / 1 / 0.01 / 1).
    """

    compensates_ego_motion = True

    def __init__(
        self,
        grid,
        match_thr: float = 0.01,
        use_giou: bool = False,
        min_hits: int = 1,
        max_age: int = 2,
        same_class: bool = True,
        init_var: float = 10.0,
        init_vel_var: float = 1e4,
        process_var: float = 1.0,
        process_vel_var: float = 0.01,
        meas_var: float = 1.0,
    ) -> None:
        if min_hits < 1 or max_age < 0:
            raise ValueError(
                f'LaGSAB3DMOTAssociator: need min_hits >= 1, max_age >= 0, got {min_hits}, {max_age}'
            )
        self.match_thr, self.use_giou = float(match_thr), bool(use_giou)
        self.min_hits, self.max_age, self.same_class = int(min_hits), int(max_age), bool(same_class)
        self.noise = dict(
            init_var=init_var,
            init_vel_var=init_vel_var,
            process_var=process_var,
            process_vel_var=process_vel_var,
            meas_var=meas_var,
        )
        super().__init__(grid)

    state_attrs = (*LaGSAssociator.state_attrs, 'tracks', 'frame_count')

    def reset(self) -> None:
        self.tracks: list[dict] = []  # dict(id, kf, label, hits, misses)
        self.frame_count = 0

    def fit_boxes(self, frame: AssocFrame) -> np.ndarray:
        """(K, 7) global boxes of the frame's instances (an empty mask gets a zero box)."""
        boxes = np.zeros((len(frame), BOX_DIM))
        voxel = np.asarray(self.grid.voxel_size)
        for k, mask in enumerate(frame.masks):
            index = np.argwhere(mask)
            if len(index):
                boxes[k] = fit_box(transform(voxel_centres(self.grid, index), frame.pose), voxel)
        return boxes

    def _associate(self, frame: AssocFrame) -> np.ndarray:
        self.frame_count += 1
        boxes = self.fit_boxes(frame)
        valid = frame.masks.any(axis=(1, 2, 3))
        for track in self.tracks:
            track['kf'].predict()
        matched_track = np.full(len(frame), -1)
        if self.tracks and len(frame):
            predicted = np.stack([t['kf'].box for t in self.tracks])
            score = box_iou_3d(boxes, predicted, giou=self.use_giou)
            ok = (score >= self.match_thr) & valid[:, None]
            if self.same_class:
                ok &= frame.labels[:, None] == np.array([t['label'] for t in self.tracks])[None]
            for r, c in match(-score, ok):
                matched_track[r] = c
        seen = set(matched_track[matched_track >= 0].tolist())
        for c, track in enumerate(self.tracks):
            if c in seen:
                track['misses'] = 0
            else:
                track['misses'] += 1
        ids = np.zeros(len(frame), dtype=np.int64)
        for r in range(len(frame)):
            if not valid[r]:
                continue
            if matched_track[r] >= 0:
                track = self.tracks[matched_track[r]]
                track['kf'].update(boxes[r])
                track['hits'] += 1
            else:
                track = dict(
                    id=self.new_id(),
                    kf=ConstantVelocityKalman(boxes[r], **self.noise),
                    label=int(frame.labels[r]),
                    hits=1,
                    misses=0,
                )
                self.tracks.append(track)
            if track['hits'] >= self.min_hits or self.frame_count <= self.min_hits:
                ids[r] = track['id']
        self.tracks = [t for t in self.tracks if t['misses'] <= self.max_age]
        return ids
