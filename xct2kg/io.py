"""Atomic file output and small table helpers.

Every writer in xct2kg goes through :func:`atomic_path` or :func:`atomic_dir`, so a crash or a
user error never leaves a half-written file or output directory behind.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
import warnings
from pathlib import Path
from typing import Iterator, Mapping, Sequence

import numpy as np

from .errors import InputError

__all__ = [
    "atomic_path",
    "atomic_dir",
    "write_json",
    "read_json",
    "write_table",
    "read_table",
    "jsonable",
]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success.

    Parameters
    ----------
    path : path-like
        Final destination. Its parent directory is created if missing.

    Yields
    ------
    pathlib.Path
        A temporary file name in the same directory (same file system, so the final
        ``os.replace`` is atomic). On an exception the temporary file is removed and the
        destination is left untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual file mode
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary directory that becomes (or is merged into) ``path`` on success.

    Parameters
    ----------
    path : path-like
        Output directory. If it already exists, the files written into the temporary
        directory replace same-named files in it one by one (``os.replace``); other files
        already there are kept.

    Yields
    ------
    pathlib.Path
        A fresh sibling directory. On an exception it is removed and ``path`` is untouched
        (and not created).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent))
    os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700
    try:
        yield tmp
        if path.exists():
            if not path.is_dir():
                raise InputError(f"output {path} exists and is not a directory")
            for item in tmp.iterdir():
                target = path / item.name
                if target.is_dir() and not item.is_dir():
                    shutil.rmtree(target)
                os.replace(item, target)
            tmp.rmdir()
        else:
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def jsonable(obj):
    """numpy values -> plain JSON values (NaN -> None, +-inf -> "inf"/"-inf")."""
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        if np.isnan(f):
            return None
        if np.isinf(f):
            return "inf" if f > 0 else "-inf"
        return f
    if isinstance(obj, Path):
        return str(obj)
    return obj


def write_json(path: str | os.PathLike, obj: Mapping) -> None:
    """Write ``obj`` as indented JSON, atomically.

    numpy scalars and arrays are converted; NaN becomes ``null`` and +-inf the strings
    ``"inf"`` / ``"-inf"`` (strict JSON has no infinities).
    """
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(jsonable(obj), indent=2) + "\n")


def read_json(path: str | os.PathLike) -> dict:
    """Read a JSON file; a missing or malformed file raises :class:`InputError`."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not valid JSON ({exc})") from None


def write_table(path: str | os.PathLike, columns: Mapping[str, Sequence]) -> None:
    """Write named columns as a CSV table with a header row, atomically.

    Parameters
    ----------
    path : path-like
        Destination ``.csv``.
    columns : mapping of str to 1-D array-like
        Column name -> values, all the same length. Integer and boolean columns are written
        as integers, float columns with 17 significant digits (round-trip exact), string
        columns as they are (they must not contain commas).
    """
    names = list(columns)
    arrays = [np.asarray(columns[n]) for n in names]
    n = {a.shape[0] for a in arrays}
    if len(n) > 1:
        shapes = dict(zip(names, [a.shape for a in arrays]))
        raise ValueError(f"columns of unequal length: {shapes}")
    formatted = []
    for a in arrays:
        if a.dtype.kind == "b":
            formatted.append(a.astype(np.int64).astype(str))
        elif a.dtype.kind in "iu":
            formatted.append(a.astype(str))
        elif a.dtype.kind == "f":
            formatted.append(np.char.mod("%.17g", a.astype(np.float64)))
        else:
            formatted.append(a.astype(str))
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="") as fh:
            fh.write(",".join(names) + "\n")
            if arrays and arrays[0].shape[0]:
                body = np.stack(formatted, axis=1)
                fh.write("\n".join(",".join(row) for row in body))
                fh.write("\n")


def read_table(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a numeric CSV table with a header row into ``{name: float64 array}``.

    Raises
    ------
    InputError
        Missing file, empty file, ragged rows or non-numeric cells.
    """
    path = Path(path)
    try:
        with open(path) as fh:
            header = fh.readline()
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text CSV file") from None
    names = [h.strip() for h in header.strip().split(",")]
    if not header.strip() or any(not n for n in names):
        raise InputError(f"{path}: missing or malformed header row")
    if len(set(names)) != len(names):
        raise InputError(f"{path}: duplicate column names in header {names}")
    try:
        with warnings.catch_warnings():  # "input contained no data": an empty table is
            warnings.simplefilter("ignore", UserWarning)  # judged by the caller, silently
            data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2, dtype=np.float64)
    except ValueError as exc:
        raise InputError(f"{path}: cannot parse table ({str(exc).splitlines()[0]})") from None
    if data.size == 0:
        data = np.empty((0, len(names)))
    if data.shape[1] != len(names):
        raise InputError(f"{path}: {data.shape[1]} values per row but {len(names)} header names")
    return {n: data[:, i].copy() for i, n in enumerate(names)}
