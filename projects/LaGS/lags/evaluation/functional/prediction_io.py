"""Prediction files for offline evaluation: ``<pred_dir>/<scene>/<token>.npz``.

Each file holds ``pano_sem`` (class per voxel) and ``pano_inst`` (track id per voxel, consistent
within the scene), integer arrays over the GT grid. Written by ``Occ4DPanopticMetric(save_dir=...)``,
read by ``tools/eval_predictions.py``.

The axis order of the stored arrays is a *layout*, which the reader must be told (it is never
guessed from the shapes: with X == Y a transposed grid has the right shape):

- ``'ours'``: [X, Y, Z], the GT grid's order (200 x 200 x 16 on Occ3D). Files we write also carry
  a marker key ``layout`` holding the axis string ``'XYZ'``.
- ``'official'``: [Z, Y, X], the order of the authors' release (no marker), int64 arrays, plus the
  strings ``sample_id`` and ``sequence_id`` (``data/prediction/occupancy.py`` ``PanopticOccupancy``).

Instance ids differ by one between the two conventions: this package marks "no instance" with 0 and
numbers instances from 1; the release marks it with -1 and numbers from 0 (track 0 is the first
detection query of a scene, a valid instance). Release id k is our id k + 1
(:func:`from_official_ids` / :func:`to_official_ids`), so no id collides with "no instance" and a
file read and written back is unchanged.

A file with a marker is read only under the layout it names, so a file whose writer recorded
another axis order is caught even where the shapes cannot tell (X == Y, or a cube).
"""

from __future__ import annotations

import zipfile
import zlib
from pathlib import Path

import numpy as np
import torch

PRED_SEM_KEY = 'pano_sem'
PRED_INST_KEY = 'pano_inst'
#: The optional marker key: a 0-d string array naming the stored axis order, e.g. 'XYZ'.
LAYOUT_KEY = 'layout'
#: Grid axes in the order of the GT grid (what the reader returns, whatever the stored layout).
GRID_AXES = 'XYZ'
#: Stored axis order of each layout the reader can be told.
LAYOUT_AXES = {'ours': 'XYZ', 'official': 'ZYX'}
LAYOUTS = tuple(LAYOUT_AXES)


class PredictionFileError(ValueError):
    """A prediction file that is missing or cannot be scored (the message names it)."""


def prediction_path(pred_dir: str | Path, scene: object, token: object) -> Path:
    """``<pred_dir>/<scene>/<token>.npz``."""
    return Path(pred_dir) / str(scene) / f'{token}.npz'


def _axes_text(axes: str) -> str:
    """'ZYX' -> '[Z, Y, X]'."""
    return '[' + ', '.join(axes) + ']'


def stored_shape(grid_shape: tuple[int, ...], layout: str) -> tuple[int, ...]:
    """The shape a file of ``layout`` stores for a grid of ``grid_shape`` ([X, Y, Z]).

    Raises:
        ValueError: an unknown layout or a grid that is not 3-D.
    """
    axes = _layout_axes(layout)
    grid_shape = tuple(int(n) for n in grid_shape)
    if len(grid_shape) != len(GRID_AXES):
        raise ValueError(f'the grid shape must be {_axes_text(GRID_AXES)}, got {grid_shape}')
    return tuple(grid_shape[GRID_AXES.index(axis)] for axis in axes)


#: "No instance" in the authors' release files (ours is 0, the id of no instance everywhere).
OFFICIAL_NO_INSTANCE = -1
#: Our id of "no instance" (instance ids are positive).
NO_INSTANCE = 0
#: The release's string keys of a prediction file.
SAMPLE_ID_KEY, SEQUENCE_ID_KEY = 'sample_id', 'sequence_id'


def to_official_ids(pano_inst: np.ndarray) -> np.ndarray:
    """Our instance ids (0 = none, ids from 1) -> the release's (-1 = none, ids from 0), int64.

    Raises:
        ValueError: negative ids (not ours).
    """
    inst = np.asarray(pano_inst).astype(np.int64)
    if (inst < NO_INSTANCE).any():
        raise ValueError(
            f'{PRED_INST_KEY} holds negative ids {np.unique(inst[inst < NO_INSTANCE])[:5].tolist()}: '
            f'ours are {NO_INSTANCE} (no instance) or positive'
        )
    return np.where(inst == NO_INSTANCE, OFFICIAL_NO_INSTANCE, inst - 1)


def from_official_ids(pano_inst: np.ndarray) -> np.ndarray:
    """The release's instance ids (-1 = none, ids from 0) -> ours (0 = none, ids from 1), int64.

    Raises:
        ValueError: ids below -1.
    """
    inst = np.asarray(pano_inst).astype(np.int64)
    if (inst < OFFICIAL_NO_INSTANCE).any():
        raise ValueError(
            f'{PRED_INST_KEY} holds ids {np.unique(inst[inst < OFFICIAL_NO_INSTANCE])[:5].tolist()} below '
            f'{OFFICIAL_NO_INSTANCE} (the release marks no instance with -1)'
        )
    return np.where(inst == OFFICIAL_NO_INSTANCE, NO_INSTANCE, inst + 1)


def _layout_axes(layout: str) -> str:
    if layout not in LAYOUT_AXES:
        raise ValueError(f'layout must be one of {LAYOUTS}, got {layout!r}')
    return LAYOUT_AXES[layout]


def _as_integer_array(name: str, value: np.ndarray | torch.Tensor) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    array = np.asarray(value)
    if array.dtype.kind not in 'iu':
        raise TypeError(f'{name} must hold integers, got dtype {array.dtype}')
    return array


def save_prediction(
    path: str | Path,
    pano_sem: np.ndarray | torch.Tensor,
    pano_inst: np.ndarray | torch.Tensor,
    *,
    layout: str = 'ours',
    sample_id: str | None = None,
    sequence_id: str | None = None,
) -> None:
    """Writes one frame's prediction (compressed .npz).

    Args:
        path: the .npz file (parent folders are created).
        pano_sem: (X, Y, Z) class per voxel.
        pano_inst: (X, Y, Z) our track id per voxel (0 = none, ids from 1).
        layout: ``'ours'`` stores [X, Y, Z] as given (dtypes kept) with the ``layout`` marker;
            ``'official'`` stores what the authors' release writes: int64 [Z, Y, X] arrays without a
            marker, ids in the release's convention (:func:`to_official_ids`: -1 = none, our id k
            stored as k - 1) and the strings ``sample_id`` / ``sequence_id``
            (:func:`load_prediction` reads both layouts).
        sample_id / sequence_id: the official layout's strings (default: the file's stem and its
            folder's name, as ``<sequence_id>/<sample_id>.npz``); unused for ``'ours'``.
    """
    axes = _layout_axes(layout)
    sem = _as_integer_array(PRED_SEM_KEY, pano_sem)
    inst = _as_integer_array(PRED_INST_KEY, pano_inst)
    if sem.shape != inst.shape:
        raise ValueError(f'{PRED_SEM_KEY} {sem.shape} and {PRED_INST_KEY} {inst.shape} differ in shape')
    if sem.ndim != len(GRID_AXES):
        raise ValueError(f'{PRED_SEM_KEY} must be an {_axes_text(GRID_AXES)} grid, got shape {sem.shape}')
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if layout == 'ours':
        marker = np.array(LAYOUT_AXES['ours'])
        np.savez_compressed(path, **{PRED_SEM_KEY: sem, PRED_INST_KEY: inst, LAYOUT_KEY: marker})
        return
    to_stored = [GRID_AXES.index(axis) for axis in axes]  # grid axis of each stored axis
    sem, inst = (np.ascontiguousarray(a.transpose(to_stored)) for a in (sem.astype(np.int64), inst))
    strings = {
        SAMPLE_ID_KEY: np.array(str(path.stem if sample_id is None else sample_id)),
        SEQUENCE_ID_KEY: np.array(str(path.parent.name if sequence_id is None else sequence_id)),
    }
    np.savez_compressed(path, **{PRED_SEM_KEY: sem, PRED_INST_KEY: to_official_ids(inst), **strings})


def load_prediction(
    path: str | Path, shape: tuple[int, ...] | None = None, *, layout: str
) -> tuple[np.ndarray, np.ndarray]:
    """Reads one prediction file, rejecting anything that could not be scored.

    Args:
        path: the .npz file.
        shape: the GT grid's shape (X, Y, Z); the stored arrays must have its shape in ``layout``
            (see :func:`stored_shape`). None accepts any 3-D shape (both arrays equal).
        layout: keyword only, required: ``'ours'`` ([X, Y, Z]) or ``'official'`` ([Z, Y, X]), the
            axis order the file stores. Never guessed; a file's ``layout`` marker, when present,
            must name the same order.

    Returns:
        (pano_sem, pano_inst), integer arrays in [X, Y, Z] order whatever the stored layout;
        ``pano_inst`` in our convention, 0 = no instance: an official file's ids are shifted
        (:func:`from_official_ids`: -1 -> 0, release id k -> k + 1, so its track 0 stays an instance).

    Raises:
        ValueError: an unknown ``layout``.
        PredictionFileError: naming the file, when it is missing, not a readable .npz, lacks a key,
            holds non-integer data, has a marker of another layout, or has the wrong shape (the
            message gives the layout, the expected and the found shape); an ``'official'`` file
            with ids below -1, or with no -1 at all but zeros (0 used for "no instance"); an
            ``'ours'`` file with negative ids.
    """
    axes = _layout_axes(layout)
    expected = None if shape is None else stored_shape(shape, layout)
    path = Path(path)
    if not path.is_file():
        raise PredictionFileError(f'prediction file {path} is missing')
    try:
        data = np.load(path, allow_pickle=False)
        if not isinstance(data, np.lib.npyio.NpzFile):
            raise PredictionFileError(
                f'prediction file {path} holds a single .npy array, not an .npz archive'
            )
        with data:
            missing = [k for k in (PRED_SEM_KEY, PRED_INST_KEY) if k not in data.files]
            if missing:
                raise PredictionFileError(
                    f'prediction file {path} lacks {missing} (it has {sorted(data.files)})'
                )
            arrays = [data[PRED_SEM_KEY], data[PRED_INST_KEY]]
            marker = data[LAYOUT_KEY] if LAYOUT_KEY in data.files else None
    except PredictionFileError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as error:
        raise PredictionFileError(f'prediction file {path} is not a readable .npz file: {error}') from error
    if marker is not None:
        recorded = str(marker[()]) if marker.dtype.kind == 'U' and marker.ndim == 0 else None
        if recorded != axes:
            raise PredictionFileError(
                f'prediction file {path} records its {LAYOUT_KEY!r} as '
                f'{recorded if recorded is not None else marker!r}, but it is read as layout '
                f'{layout!r} ({_axes_text(axes)}): the arrays would be scored transposed'
            )
    for name, array in zip((PRED_SEM_KEY, PRED_INST_KEY), arrays):
        if array.dtype.kind not in 'iu':
            raise PredictionFileError(f'prediction file {path}: {name} has dtype {array.dtype}, not integer')
        wanted = arrays[0].shape if expected is None else expected
        if array.shape != wanted or array.ndim != len(axes):
            raise PredictionFileError(
                f'prediction file {path}: {name} has shape {array.shape}, expected '
                f'{wanted if len(wanted) == len(axes) else "a 3-D grid"} for layout {layout!r} '
                f'({_axes_text(axes)}' + ('' if shape is None else f' of the grid {tuple(shape)}') + ')'
            )
    if layout == 'official':
        inst = arrays[1]
        bad = inst < OFFICIAL_NO_INSTANCE
        if bad.any():
            raise PredictionFileError(
                f'prediction file {path}: {PRED_INST_KEY} holds ids {np.unique(inst[bad])[:5].tolist()} '
                f'below {OFFICIAL_NO_INSTANCE} (the release marks no instance with -1)'
            )
        if inst.size and not (inst == OFFICIAL_NO_INSTANCE).any() and (inst == 0).any():
            # Every real frame has voxels without an instance (free, stuff): a file without a single
            # -1 but with 0s used 0 for "no instance", which read as the release's ids (0 is a valid
            # track) would turn all of those voxels into one object.
            raise PredictionFileError(
                f'prediction file {path}: {PRED_INST_KEY} has no {OFFICIAL_NO_INSTANCE} anywhere but '
                f'{int((inst == 0).sum())} zeros: the release marks no instance with '
                f'{OFFICIAL_NO_INSTANCE}, so this file looks written with 0 = no instance (layout '
                "'ours' without its marker?)"
            )
        arrays[1] = from_official_ids(inst)
    else:
        negative = arrays[1] < NO_INSTANCE
        if negative.any():
            # our layout marks no instance with 0: a negative id would pass as 'no instance' (or, in
            # a tracker, as a fresh id) and be scored as something it is not
            raise PredictionFileError(
                f'prediction file {path}: {PRED_INST_KEY} holds negative ids '
                f'{np.unique(arrays[1][negative])[:5].tolist()} ({int(negative.sum())} voxels); layout '
                f'{layout!r} marks no instance with {NO_INSTANCE} and instances with ids > 0: fix the '
                'writer or the --layout'
            )
    to_grid = [axes.index(axis) for axis in GRID_AXES]  # stored axis of each grid axis
    if to_grid != list(range(len(axes))):
        arrays = [np.ascontiguousarray(array.transpose(to_grid)) for array in arrays]
    return arrays[0], arrays[1]
