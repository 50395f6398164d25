"""Lossless, code-free storage of a :class:`hybrid.data.Dataset` as ``.npz``.

Layout (schema version :data:`SCHEMA_VERSION`), one array per member of a
``numpy.savez_compressed`` archive, all readable with
``numpy.load(path, allow_pickle=False)`` (loading never executes code):

=====================  ==========================================================
``schema_version``     int64 scalar
``name_json``          unicode scalar, ``json.dumps(name)`` (JSON keeps every character;
                       a bare numpy unicode scalar would drop trailing NULs)
``sensor``             unicode scalar, a :class:`hybrid.data.SensorKind` value
``meta_json``          unicode scalar, ``json.dumps(meta)``; numpy scalars in ``meta`` are
                       stored as the equal Python numbers
``domain``             float64 (6,), :meth:`hybrid.data.Grid.as_array`
``max_range``          float64 scalar
``initial_pose`` ...   every required array of the dataset under its field name
``has_<field>``        bool scalar for each optional array (``times``,
                       ``true_poses``, ``true_landmarks``, ``anchor_positions``,
                       ``pose_ids``); the array itself is stored only when present
=====================  ==========================================================

Arrays keep their dtype and shape, floats their exact bits. Files are written
atomically (a temporary file in the same folder, then :func:`os.replace`).
"""

from __future__ import annotations

import io
import json
import os
import tempfile
import zipfile
import zlib
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from hybrid.data import Dataset, Grid, SensorKind
from hybrid.errors import DataError, FileFormatError

__all__ = ["SCHEMA_VERSION", "save_dataset", "load_dataset", "atomic_write_bytes",
           "atomic_write_text", "to_tum"]

#: Version of the on-disk layout written by :func:`save_dataset`.
SCHEMA_VERSION = 1

_REQUIRED_ARRAYS = ("initial_pose", "initial_cov", "odometry", "odometry_cov", "meas_offsets",
                    "meas_ids", "meas_z", "meas_cov", "landmark_ids", "anchor_ids")
_OPTIONAL_ARRAYS = ("times", "true_poses", "true_landmarks", "anchor_positions", "pose_ids")
_STRINGS = ("name_json", "sensor", "meta_json")
_ZIP_MAGIC = b"PK\x03\x04"
_EMPTY_ZIP_MAGIC = b"PK\x05\x06"


def _plain_meta(value: object, where: str = "") -> object:
    """``value`` with numpy scalars made Python numbers; DataError unless JSON round-trips it.

    Values must be str, int, float, bool, None, list or dict with str keys (recursively);
    tuples are refused because they would come back as lists.
    """
    if value is None or isinstance(value, bool | str):
        return value
    if isinstance(value, np.bool_ | np.integer | np.floating):
        return value.item()
    if isinstance(value, int | float):
        return value
    if isinstance(value, list):
        return [_plain_meta(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise DataError(f"meta{where} has a non-string key {k!r}; JSON would turn it "
                                f"into a string")
            out[k] = _plain_meta(v, f"{where}[{k!r}]")
        return out
    raise DataError(f"meta{where} is a {type(value).__name__}, which JSON cannot store "
                    f"losslessly (use str, int, float, bool, None, list or dict)")


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temporary file, fsync, ``os.replace``).

    The file gets the permissions a plain ``open(path, "w")`` would give (``0o666``
    less the umask), not the ``0o600`` of the temporary file. The folder is created.

    Raises
    ------
    OSError
        Naming ``path`` (a full disk, a read-only folder); nothing is left behind.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise OSError(exc.errno, f"cannot write {path}: {exc.strerror or exc}") from exc
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        if isinstance(exc, OSError):
            raise OSError(exc.errno, f"cannot write {path}: {exc.strerror or exc}") from exc
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """:func:`atomic_write_bytes` of UTF-8 text."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def save_dataset(dataset: Dataset, path: str | os.PathLike) -> Path:
    """Write ``dataset`` to ``path`` as a compressed ``.npz`` (atomically).

    Parameters
    ----------
    dataset : Dataset
    path : str or path-like
        Destination; written exactly there (no suffix is added). Its folder must exist.

    Returns
    -------
    Path
        The path written.

    Raises
    ------
    DataError
        When ``meta`` holds values JSON cannot round-trip exactly (tuples, non-string
        keys, other objects), or an array holds Python objects; nothing is written then.
    """
    path = Path(path)
    meta = _plain_meta(dict(dataset.meta))
    arrays: dict[str, np.ndarray] = {
        "schema_version": np.array(SCHEMA_VERSION, dtype=np.int64),
        "name_json": np.array(json.dumps(str(dataset.name)), dtype=np.str_),
        "sensor": np.array(SensorKind(dataset.sensor).value, dtype=np.str_),
        "meta_json": np.array(json.dumps(meta), dtype=np.str_),
        "domain": dataset.domain.as_array(),
        "max_range": np.array(float(dataset.max_range), dtype=np.float64),
    }
    for name in _REQUIRED_ARRAYS:
        arrays[name] = np.asarray(getattr(dataset, name))
    for name in _OPTIONAL_ARRAYS:
        value = getattr(dataset, name)
        arrays[f"has_{name}"] = np.array(value is not None)
        if value is not None:
            arrays[name] = np.asarray(value)
    for name, a in arrays.items():
        if a.dtype.hasobject:
            raise DataError(f"field {name!r} holds Python objects and cannot be stored without "
                            f"pickling")
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)  # type: ignore[arg-type]  # numpy stub: **kwds meet allow_pickle: bool
    atomic_write_bytes(path, buf.getvalue())
    return path


def _classify_unreadable(path: Path) -> str:
    """'truncated' or 'corrupt', judged from the file's first bytes."""
    with open(path, "rb") as fh:
        head = fh.read(4)
    if len(head) == 0:
        return "truncated (empty file)"
    if head in (_ZIP_MAGIC, _EMPTY_ZIP_MAGIC) or _ZIP_MAGIC.startswith(head):
        return "truncated or damaged .npz archive"
    return f"corrupt: not an .npz archive (first bytes {head.hex()})"


def load_dataset(path: str | os.PathLike) -> Dataset:
    """Read a dataset written by :func:`save_dataset`; never executes code.

    Parameters
    ----------
    path : str or path-like

    Returns
    -------
    Dataset
        Equal field by field (dtypes included) to the one saved.

    Raises
    ------
    FileNotFoundError
        When ``path`` does not exist.
    FileFormatError
        Naming the path and saying which: truncated, corrupt, missing 'X',
        version N not supported, or invalid contents (with the step and landmark
        of the :class:`DataError` that :meth:`Dataset.validate` raised).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such dataset file")
    try:
        npz = np.load(path, allow_pickle=False)
    except (zipfile.BadZipFile, zlib.error, EOFError, ValueError, OSError) as exc:
        what = _classify_unreadable(path)
        # numpy's own text for a non-archive suggests unpickling the file: never repeat it
        detail = f" ({exc})" if what.startswith("truncated") else ""
        raise FileFormatError(what + detail, path=str(path)) from exc
    if not isinstance(npz, np.lib.npyio.NpzFile):
        raise FileFormatError("corrupt: a single .npy array, not an .npz dataset archive",
                              path=str(path))
    with npz:
        files = set(npz.files)

        def get(name: str) -> np.ndarray:
            if name not in files:
                raise FileFormatError(f"missing '{name}'", path=str(path))
            try:
                return npz[name]
            except ValueError as exc:  # object arrays refused without pickle
                raise FileFormatError(f"corrupt: member '{name}' cannot be read without "
                                      f"pickle ({exc})", path=str(path)) from exc
            except (zipfile.BadZipFile, zlib.error, EOFError, OSError) as exc:
                raise FileFormatError(f"corrupt or truncated member '{name}' ({exc})",
                                      path=str(path)) from exc

        version = get("schema_version")
        if version.shape != () or version.dtype.kind not in "iu":
            raise FileFormatError(f"corrupt: schema_version must be an integer scalar, got "
                                  f"dtype {version.dtype} shape {version.shape}", path=str(path))
        if int(version) != SCHEMA_VERSION:
            raise FileFormatError(f"schema version {int(version)} not supported (this build "
                                  f"reads version {SCHEMA_VERSION})", path=str(path))
        strings = {}
        for name in _STRINGS:
            a = get(name)
            if a.shape != () or a.dtype.kind != "U":
                raise FileFormatError(f"corrupt: '{name}' must be a unicode scalar, got dtype "
                                      f"{a.dtype} shape {a.shape}", path=str(path))
            strings[name] = str(a)
        try:
            meta = json.loads(strings["meta_json"])
            ds_name = json.loads(strings["name_json"])
        except json.JSONDecodeError as exc:
            raise FileFormatError(f"corrupt: a JSON member is not valid JSON ({exc})",
                                  path=str(path)) from exc
        if not isinstance(meta, dict):
            raise FileFormatError("corrupt: 'meta_json' must hold a JSON object",
                                  path=str(path))
        if not isinstance(ds_name, str):
            raise FileFormatError("corrupt: 'name_json' must hold a JSON string",
                                  path=str(path))
        fields: dict[str, np.ndarray | None] = {name: get(name) for name in _REQUIRED_ARRAYS}
        for name in _OPTIONAL_ARRAYS:
            flag = get(f"has_{name}")
            if flag.shape != () or flag.dtype != np.bool_:
                raise FileFormatError(f"corrupt: 'has_{name}' must be a boolean scalar",
                                      path=str(path))
            fields[name] = get(name) if bool(flag) else None
        max_range = get("max_range")
        domain = get("domain")
    if max_range.shape != () or max_range.dtype.kind != "f":
        raise FileFormatError("corrupt: 'max_range' must be a float scalar", path=str(path))
    try:
        sensor = SensorKind(strings["sensor"])
    except ValueError as exc:
        raise FileFormatError(f"invalid contents: unknown sensor kind {strings['sensor']!r}",
                              path=str(path)) from exc
    for name, arr in fields.items():
        if arr is not None and arr.dtype.kind not in "biuf":
            raise FileFormatError(f"corrupt: '{name}' has non-numeric dtype "
                                  f"{arr.dtype}", path=str(path))
    try:
        grid = Grid.from_array(domain)
        return Dataset(name=ds_name, sensor=sensor, domain=grid,
                       max_range=float(max_range),
                       meta=meta, **fields)  # type: ignore[arg-type]
    except DataError as exc:
        raise FileFormatError(f"invalid contents: {exc}", path=str(path)) from exc
    except (TypeError, IndexError) as exc:  # shapes so wrong that validation cannot index
        raise FileFormatError(f"invalid contents: {exc}", path=str(path)) from exc


def to_tum(poses: NDArray[np.float64], times: NDArray[np.float64] | None = None) -> str:
    """A trajectory in TUM format: ``timestamp x y z qx qy qz qw`` per line.

    Parameters
    ----------
    poses : ndarray, shape (T, 3)
        Planar poses ``(x, y, phi)``; ``z = 0`` and the quaternion is a rotation
        by ``phi`` about the z axis.
    times : ndarray, shape (T,), optional
        Time stamps in seconds; the pose index when omitted or not finite.
    """
    p = np.asarray(poses, dtype=float)
    t = np.arange(len(p), dtype=float) if times is None else np.asarray(times, dtype=float)
    if len(t) != len(p) or not np.all(np.isfinite(t)):
        t = np.arange(len(p), dtype=float)
    half = 0.5 * p[:, 2]
    rows = np.column_stack([t, p[:, 0], p[:, 1], np.zeros(len(p)), np.zeros(len(p)),
                            np.zeros(len(p)), np.sin(half), np.cos(half)])
    return "".join(" ".join(f"{v:.9g}" for v in row) + "\n" for row in rows)
