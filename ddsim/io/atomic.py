"""Atomic writers: every file ddsim writes appears whole or not at all.

A temporary sibling (same directory, so the rename never crosses a file system)
is written, fsynced and then renamed into place with os.replace. A crash or an
exception leaves the previous file (or nothing), never a half-written one.
"""
from __future__ import annotations

import contextlib
import io
import json
import os
import secrets
import shutil
import zipfile
from pathlib import Path

import numpy as np

# Fixed zip member timestamp: np.savez stamps the wall clock into the archive,
# which would make reruns of a stage produce different bytes.
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)


def _temp_sibling(path: Path, suffix: str) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.{suffix}")


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:          # some platforms cannot open directories
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_sibling(path, "tmp")
    # os.open with 0o666 honours the umask; tempfile.mkstemp would leave 0600 files.
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)


def atomic_write_text(path, text: str, encoding: str = "utf-8") -> None:
    atomic_write_bytes(path, text.encode(encoding))


def to_jsonable(obj):
    """Plain JSON types from nested dicts/lists/tuples holding numpy scalars and arrays."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    return obj


def dumps_json(obj) -> str:
    """The canonical text of a ddsim JSON file (sorted keys, indent 2, no NaN)."""
    return json.dumps(to_jsonable(obj), sort_keys=True, indent=2, allow_nan=False) + "\n"


def atomic_write_json(path, obj) -> None:
    atomic_write_text(path, dumps_json(obj))


def npz_bytes(**arrays) -> bytes:
    """An .npz archive readable by np.load, with sorted members and fixed timestamps."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
        for key in sorted(arrays):
            a = np.asarray(arrays[key])
            if a.dtype.hasobject:
                raise ValueError(f"{key}: object arrays cannot be written without pickle")
            info = zipfile.ZipInfo(key + ".npy", date_time=_ZIP_DATE)
            info.external_attr = 0o644 << 16
            with zf.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, a, allow_pickle=False)
    return buf.getvalue()


def atomic_savez(path, **arrays) -> None:
    atomic_write_bytes(path, npz_bytes(**arrays))


@contextlib.contextmanager
def atomic_dir(path):
    """Yield an empty temporary sibling directory; on success it replaces `path`.

    On an exception the temporary directory is removed and `path` is untouched.
    An existing `path` is moved aside first (a non-empty directory cannot be
    renamed over), so readers see the old folder, briefly nothing, then the new
    one; never a mixture.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_sibling(path, "tmp")
    os.mkdir(tmp)
    try:
        yield tmp
        _fsync_dir(tmp)
        old = None
        if path.exists() or path.is_symlink():
            old = _temp_sibling(path, "old")
            os.rename(path, old)
        try:
            os.rename(tmp, path)
        except BaseException:
            if old is not None:
                os.rename(old, path)
            raise
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if old is not None:
        if old.is_dir() and not old.is_symlink():
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.unlink(old)
    _fsync_dir(path.parent)
