"""Reading the data pipeline's files so that every failure names the file (and key) at fault.

numpy and pickle report a corrupt file with a bare ``BadZipFile`` / ``UnpicklingError`` /
``EOFError`` that names neither the file nor the array; a data set has hundreds of thousands of
files, so the loaders of this package read through these helpers instead.
"""

from __future__ import annotations

import io
import json
import os.path as osp
import pickle
import zipfile
import zlib
from typing import Any

import numpy as np
from mmengine.fileio import get, load

#: What numpy raises for a file that is not an .npz archive, a truncated one or a damaged member
#: (bad CRC / deflate stream, broken .npy header, pickled object arrays with allow_pickle=False).
NPZ_ERRORS: tuple[type[BaseException], ...] = (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError)


#: Info-file extensions read as pickles (mmengine's ``load`` does the same).
PICKLE_EXTENSIONS = ('.pkl', '.pickle')


class DataFileError(ValueError):
    """A data file that exists but cannot be read or parsed; the message names it (and the key)."""


def read_bytes(path: str, backend_args: dict | None = None, what: str = 'file') -> bytes:
    """The raw bytes of ``path`` through mmengine's file backends.

    Raises:
        FileNotFoundError: ``'<what> not found: <path>'``.
        OSError: any other read failure, naming the path.
    """
    try:
        return get(path, backend_args=backend_args)
    except FileNotFoundError as e:
        raise FileNotFoundError(f'{what} not found: {path}') from e
    except OSError as e:
        raise OSError(f'{what} {path} cannot be read: {e}') from e


def load_npz(
    path: str, backend_args: dict | None = None, raw: bytes | None = None, what: str = 'npz file'
) -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` archive, read eagerly (``allow_pickle=False``).

    Args:
        path: the file (also what error messages name).
        backend_args: mmengine file backend arguments.
        raw: the file's bytes if already read (then ``path`` is only used in messages).
        what: how messages call the file, e.g. ``'occupancy labels'``.

    Returns:
        {key: array} in the archive's order.

    Raises:
        FileNotFoundError: the file does not exist.
        DataFileError: not an .npz archive (e.g. truncated), or key ``k`` cannot be decoded; the
            message names ``path`` (and ``k``).
    """
    if raw is None:
        raw = read_bytes(path, backend_args, what)
    try:
        npz = np.load(io.BytesIO(raw), allow_pickle=False)
    except NPZ_ERRORS as e:
        raise DataFileError(
            f'{what} {path} is not a readable .npz archive ({len(raw)} bytes; {type(e).__name__}: {e})'
        ) from e
    if not isinstance(npz, np.lib.npyio.NpzFile):
        raise DataFileError(f'{what} {path} is a single .npy array, not an .npz archive of named arrays')
    data = {}
    with npz:
        for key in npz.files:
            try:
                data[key] = npz[key]
            except NPZ_ERRORS as e:
                raise DataFileError(
                    f'{what} {path}: key {key!r} cannot be read (damaged archive; {type(e).__name__}: {e})'
                ) from e
    return data


def load_pickle(path: str, backend_args: dict | None = None, what: str = 'info file') -> Any:
    """The object of a pickle file (info files), with failures naming the path.

    Raises:
        FileNotFoundError: the file does not exist.
        DataFileError: the file is not a pickle, or a truncated one.
    """
    raw = read_bytes(path, backend_args, what)
    try:
        return pickle.loads(raw)
    except Exception as e:  # damaged pickles raise arbitrary types; re-raised naming the path
        raise DataFileError(
            f'{what} {path} is not a readable pickle (truncated or another format? {len(raw)} bytes; '
            f'{type(e).__name__}: {e})'
        ) from e


def load_info_file(path: str, backend_args: dict | None = None) -> Any:
    """An info file as mmengine's ``load`` reads it (``.pkl`` pickle, ``.json``), naming the path on failure.

    Raises:
        FileNotFoundError: the file does not exist.
        DataFileError: it cannot be parsed in the format its extension names.
    """
    ext = osp.splitext(str(path))[1].lower()
    if ext == '.json':
        raw = read_bytes(path, backend_args, 'info file')
        try:
            return json.loads(raw)
        except ValueError as e:  # JSONDecodeError and UnicodeDecodeError
            raise DataFileError(f'info file {path} is not valid JSON ({type(e).__name__}: {e})') from e
    if ext in PICKLE_EXTENSIONS:
        return load_pickle(path, backend_args, 'info file')
    try:  # other formats mmengine knows (yaml)
        return load(path, backend_args=backend_args)
    except FileNotFoundError as e:
        raise FileNotFoundError(f'info file not found: {path}') from e
    except Exception as e:  # parser errors of any type; re-raised naming the path
        raise DataFileError(f'info file {path} cannot be parsed ({type(e).__name__}: {e})') from e


def load_json(path: str, what: str = 'JSON file') -> Any:
    """A local JSON file, naming the path when it is missing or not valid JSON."""
    if not osp.isfile(path):
        raise FileNotFoundError(f'{what} not found: {path}')
    with open(path, 'rb') as f:
        raw = f.read()
    try:
        return json.loads(raw)
    except ValueError as e:
        raise DataFileError(f'{what} {path} is not valid JSON ({type(e).__name__}: {e})') from e
