"""Point-cloud and rigid-transform file I/O.

Every failure is a :class:`~hybridpoint.errors.FileFormatError` (the file) or a
:class:`~hybridpoint.errors.PointCloudError` (its content) with a one-line message that starts with the
path; library exceptions never escape. Binary formats are read with one vectorised ``np.fromfile`` and
ASCII formats with ``np.loadtxt`` (C parser), never a Python loop over points.

Readers by extension (case-insensitive)::

    .ply (ascii / binary, either endianness)   .pcd (ascii / binary)   .npy  .npz  .pth (3DMatch)
    .bin (KITTI velodyne, N x 4 float32)       .xyz  .txt  .csv        .las  .laz (laspy)

Writers: ``.ply`` (binary little endian, optional RGB), ``.pcd`` (binary), ``.npy``, ``.xyz``/``.txt``/``.csv``.
All writes are atomic (temporary file in the same directory, fsync, ``os.replace``).
"""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any, Union

import numpy as np

from ..errors import FileFormatError, HybridPointError, PointCloudError
from ..utils.files import atomic_write  # its former home: still importable from here

PathLike = Union[str, "os.PathLike[str]"]

POINT_READ_FORMATS = (".ply", ".pcd", ".npy", ".npz", ".pth", ".bin", ".xyz", ".txt", ".csv", ".las", ".laz")
POINT_WRITE_FORMATS = (".ply", ".pcd", ".npy", ".xyz", ".txt", ".csv")
TRANSFORM_FORMATS = (".txt", ".npy", ".json")
TRANSFORM_CONVENTION = "maps src into ref (ref = R @ src + t)"
ROTATION_TOL = 1e-4  # %.10f text round-trips are ~1e-10; 1e-4 still rejects scaled or sheared matrices

def _oneline(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text[:240]}" if text else type(exc).__name__


def _fail(path: Path, problem: str) -> FileFormatError:
    return FileFormatError(f"{path}: {problem}")


def _check_readable(path: PathLike, formats: tuple[str, ...], what: str) -> tuple[Path, str]:
    """Return ``(path, lowercase extension)`` or raise for missing / directory / empty / unknown files."""
    path = Path(os.fspath(path))
    ext = path.suffix.lower()
    if not path.exists():
        raise _fail(path, "no such file")
    if path.is_dir():
        raise _fail(path, f"is a directory, expected a {what} file")
    if ext not in formats:
        shown = f"extension '{path.suffix}'" if path.suffix else "no extension"
        raise _fail(path, f"unsupported {what} file ({shown}); supported: {', '.join(formats)}")
    if path.stat().st_size == 0:
        raise _fail(path, "is empty (0 bytes)")
    return path, ext


# --------------------------------------------------------------------------------------------- reading


def _xyz_columns(path: Path, arr: Any) -> np.ndarray:
    """(N, >=3) numeric array, or a structured array with x/y/z fields -> (N, 3) float64."""
    arr = np.asarray(arr)
    if arr.dtype.names is not None:
        if not {"x", "y", "z"} <= set(arr.dtype.names):
            raise _fail(path, f"structured array without x/y/z fields (fields: {', '.join(arr.dtype.names)})")
        arr = np.stack([arr["x"], arr["y"], arr["z"]], axis=-1)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise _fail(path, f"expected an (N, >=3) array of points, got shape {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        raise _fail(path, f"expected a numeric array, got dtype {arr.dtype}")
    return np.ascontiguousarray(arr[:, :3], dtype=np.float64)


def _loadtxt(path: Path, source: Any, **kwargs: Any) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "input contained no data" is reported below as an error
        data = np.loadtxt(source, dtype=np.float64, ndmin=2, **kwargs)
    if data.size == 0:
        raise _fail(path, "contains no numeric rows")
    return data


def _check_magic(path: Path, magic: bytes, kind: str) -> None:
    # np.load treats any file without the magic as a pickle and reports that confusingly.
    with open(path, "rb") as f:
        if f.read(len(magic)) != magic:
            raise _fail(path, f"not a {kind} file (bad magic bytes)")


def _read_npy(path: Path) -> np.ndarray:
    _check_magic(path, b"\x93NUMPY", ".npy")
    return _xyz_columns(path, np.load(path, allow_pickle=False))


def _read_npz(path: Path) -> np.ndarray:
    _check_magic(path, b"PK", ".npz (zip)")
    with np.load(path, allow_pickle=False) as npz:
        keys = list(npz.keys())
        key = next((k for k in ("points", "arr_0") if k in keys), keys[0] if len(keys) == 1 else None)
        if key is None:
            raise _fail(path, f"no 'points' or 'arr_0' array among {len(keys)} keys ({', '.join(keys[:8])})")
        return _xyz_columns(path, npz[key])


def _read_pth(path: Path) -> np.ndarray:
    import torch

    from ..utils.unpickle import load_torch_array

    obj = load_torch_array(path)  # weights_only=True plus the NumPy array globals: a file cannot run code
    if isinstance(obj, dict):
        if "points" not in obj:
            raise _fail(path, f"dict without a 'points' key (keys: {', '.join(map(str, list(obj)[:8]))})")
        obj = obj["points"]
    if isinstance(obj, torch.Tensor):
        obj = obj.detach().cpu().double().numpy()
    if not isinstance(obj, np.ndarray):
        raise _fail(path, f"expected a NumPy array, tensor or dict with 'points', got {type(obj).__name__}")
    return _xyz_columns(path, obj)


def _read_kitti_bin(path: Path) -> np.ndarray:
    size = path.stat().st_size
    if size % 16:
        raise _fail(path, f"truncated KITTI scan: {size} bytes is not a multiple of 16 (N x 4 float32)")
    return np.ascontiguousarray(np.fromfile(path, dtype="<f4").reshape(-1, 4)[:, :3], dtype=np.float64)


def _read_text(path: Path) -> np.ndarray:
    with open(path, encoding="utf-8", errors="replace") as f:
        for number, line in enumerate(f):
            if line.strip() and not line.lstrip().startswith("#"):
                break
        else:
            raise _fail(path, "contains no numeric rows")
    line = line.split("#", 1)[0]
    delimiter = "," if "," in line else None
    try:  # a non-numeric first row is a column header ("x,y,z")
        [float(t) for t in line.split(delimiter)]
        skip = 0
    except ValueError:
        skip = number + 1
    return _xyz_columns(path, _loadtxt(path, path, delimiter=delimiter, comments="#", skiprows=skip))


def _read_las(path: Path) -> np.ndarray:
    try:
        import laspy
    except ImportError:
        raise _fail(path, "reading .las/.laz needs the 'laspy' package (pip install 'laspy[lazrs]')") from None
    try:
        las = laspy.read(path)
    except Exception as exc:
        if path.suffix.lower() == ".laz" and "backend" in str(exc).lower():
            raise _fail(path, "reading .laz needs a LAZ backend (pip install lazrs)") from None
        raise
    return np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)]).astype(np.float64)


def _read_header(f: IO[bytes], path: Path, magic: bytes | None, last: bytes) -> list[list[str]]:
    """Read ASCII header lines (split into tokens) up to and including the one starting with ``last``."""
    lines: list[list[str]] = []
    for number in range(1000):
        raw = f.readline(4096)
        if not raw:
            raise _fail(path, f"header ends before its '{last.decode()}' line")
        if number == 0 and magic is not None and raw.strip() != magic:
            raise _fail(path, f"not a {path.suffix.lower()} file (first line is not '{magic.decode()}')")
        try:
            tokens = raw.decode("ascii").split()
        except UnicodeDecodeError:
            raise _fail(path, f"header line {number + 1} is not ASCII text") from None
        if tokens and not tokens[0].startswith("#"):
            lines.append(tokens)
            if raw.startswith(last):
                return lines
    raise _fail(path, f"no '{last.decode()}' line in the first 1000 header lines")


def _fromfile(f: IO[bytes], path: Path, dtype: np.dtype, count: int, what: str) -> np.ndarray:
    """Read ``count`` records from the current position in one call, refusing truncated files."""
    available = os.fstat(f.fileno()).st_size - f.tell()
    if available < count * dtype.itemsize:
        raise _fail(path, f"truncated: header declares {count} {what} ({count * dtype.itemsize} bytes) "
                          f"but only {available} bytes follow it")
    return np.fromfile(f, dtype=dtype, count=count)


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
_PLY_ORDER = {"binary_little_endian": "<", "binary_big_endian": ">", "ascii": ""}


def _read_ply(path: Path) -> np.ndarray:
    """Fast path for the usual layout (scalar vertex properties); anything else goes through plyfile."""
    with open(path, "rb") as f:
        header = _read_header(f, path, b"ply", b"end_header")
        fmt = next((ln[1] for ln in header if ln[0] == "format" and len(ln) >= 2), None)
        if fmt not in _PLY_ORDER:
            raise _fail(path, f"unknown PLY format {fmt!r} (expected ascii or binary_*_endian)")
        elements: list[tuple[str, int, list[list[str]]]] = []
        for ln in header:
            if ln[0] == "element" and len(ln) == 3 and ln[2].isdigit():
                elements.append((ln[1], int(ln[2]), []))
            elif ln[0] == "property" and elements:
                elements[-1][2].append(ln[1:])
            elif ln[0] not in ("ply", "format", "comment", "obj_info", "end_header"):
                raise _fail(path, f"malformed PLY header line {' '.join(ln)!r}")
        index = next((i for i, e in enumerate(elements) if e[0] == "vertex"), None)
        if index is None:
            raise _fail(path, "no 'vertex' element in the PLY header")
        before, (_, count, props) = elements[:index], elements[index]
        names = [p[-1] for p in props]
        if not {"x", "y", "z"} <= set(names):
            raise _fail(path, f"vertex element has no x/y/z properties (has: {', '.join(names)})")
        has_list = any(p[0] == "list" for e in elements[: index + 1] for p in e[2])
        if count == 0:
            return np.empty((0, 3))
        if fmt == "ascii" and not any(p[0] == "list" for p in props):
            # One line per element item, list properties included, so earlier elements are skipped by rows.
            cols = tuple(names.index(c) for c in "xyz")
            data = _loadtxt(path, f, usecols=cols, skiprows=sum(e[1] for e in before), max_rows=count,
                            comments=None)
            if data.shape[0] < count:
                raise _fail(path, f"truncated: header declares {count} vertices but the file has {data.shape[0]}")
            return np.ascontiguousarray(data)
        if fmt != "ascii" and not has_list:
            order = _PLY_ORDER[fmt]
            try:
                dtypes = [np.dtype([(f"p{j}", order + _PLY_TYPES[p[0]]) for j, p in enumerate(e[2])])
                          for e in elements[: index + 1]]
            except KeyError as exc:
                raise _fail(path, f"unknown PLY property type {exc.args[0]!r}") from None
            f.seek(f.tell() + sum(d.itemsize * e[1] for d, e in zip(dtypes, before)))
            records = _fromfile(f, path, dtypes[-1], count, "vertices")
            return np.stack([records[f"p{names.index(c)}"] for c in "xyz"], axis=-1).astype(np.float64)
    import plyfile

    vertex = plyfile.PlyData.read(str(path))["vertex"].data
    return np.stack([vertex["x"], vertex["y"], vertex["z"]], axis=-1).astype(np.float64)


_PCD_KINDS = {"F": "f", "I": "i", "U": "u"}


def _read_pcd(path: Path) -> np.ndarray:
    with open(path, "rb") as f:
        header = {ln[0].upper(): ln[1:] for ln in _read_header(f, path, None, b"DATA")}
        fields = header.get("FIELDS", header.get("COLUMNS"))
        if not fields or "DATA" not in header:
            raise _fail(path, "not a PCD file (no FIELDS line before DATA)")
        data_kind = (header["DATA"] or [""])[0].lower()
        if data_kind == "binary_compressed":
            raise _fail(path, "DATA binary_compressed is unsupported; re-save it as binary or ascii "
                              "(e.g. pcl_convert_pcd_ascii_binary in.pcd out.pcd 1)")
        if data_kind not in ("ascii", "binary"):
            raise _fail(path, f"unknown PCD DATA kind {data_kind!r}")
        try:
            counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
            points = int(header["POINTS"][0]) if "POINTS" in header else \
                int(header["WIDTH"][0]) * int(header.get("HEIGHT", ["1"])[0])
        except (ValueError, KeyError, IndexError):
            raise _fail(path, "malformed COUNT/POINTS/WIDTH/HEIGHT in the PCD header") from None
        if len(counts) != len(fields) or not {"x", "y", "z"} <= set(fields):
            raise _fail(path, f"PCD header needs x, y, z fields and one COUNT per field (FIELDS {' '.join(fields)})")
        if any(counts[fields.index(c)] != 1 for c in "xyz"):
            raise _fail(path, "PCD x/y/z fields must have COUNT 1")
        if points == 0:
            return np.empty((0, 3))
        if data_kind == "ascii":
            starts = np.cumsum([0] + counts)
            data = _loadtxt(path, f, usecols=tuple(int(starts[fields.index(c)]) for c in "xyz"),
                            max_rows=points, comments=None)
            if data.shape[0] < points:
                raise _fail(path, f"truncated: header declares {points} points but the file has {data.shape[0]}")
            return np.ascontiguousarray(data)
        sizes, kinds = header.get("SIZE", []), header.get("TYPE", [])
        if len(sizes) != len(fields) or len(kinds) != len(fields) or any(k not in _PCD_KINDS for k in kinds):
            raise _fail(path, "binary PCD needs one SIZE and one TYPE (F, I or U) per field")
        try:  # names f0.. because PCL pads records with repeated '_' fields
            dtype = np.dtype([(f"f{i}", f"<{_PCD_KINDS[k]}{s}", (c,) if c > 1 else ())
                              for i, (k, s, c) in enumerate(zip(kinds, sizes, counts))])
        except TypeError:
            raise _fail(path, f"unsupported PCD SIZE/TYPE combination {list(zip(sizes, kinds))}") from None
        records = _fromfile(f, path, dtype, points, "points")
        return np.stack([records[f"f{fields.index(c)}"] for c in "xyz"], axis=-1).astype(np.float64)


_READERS: dict[str, Callable[[Path], np.ndarray]] = {
    ".ply": _read_ply, ".pcd": _read_pcd, ".npy": _read_npy, ".npz": _read_npz, ".pth": _read_pth,
    ".bin": _read_kitti_bin, ".xyz": _read_text, ".txt": _read_text, ".csv": _read_text,
    ".las": _read_las, ".laz": _read_las,
}


def read_points(path: PathLike) -> np.ndarray:
    """Read the xyz coordinates of a point-cloud file.

    Args:
        path: a file with one of the extensions in ``POINT_READ_FORMATS`` (case-insensitive). Extra columns
            (KITTI reflectance, colours, normals) are dropped.

    Returns:
        (N, 3) float64 C-contiguous array. The content is not checked (NaN rows, N < 3 are possible);
        use :func:`as_points` or :func:`validate_points` for that.

    Raises:
        FileFormatError: missing file, directory, empty file, unknown extension, truncated or corrupt data.
    """
    path, ext = _check_readable(path, POINT_READ_FORMATS, "point-cloud")
    try:
        return _READERS[ext](path)
    except HybridPointError:
        raise
    except Exception as exc:
        raise _fail(path, f"cannot read {ext} file ({_oneline(exc)})") from None


# ------------------------------------------------------------------------------------------ validation


def validate_points(points: Any, name: str = "points", min_points: int = 3) -> np.ndarray:
    """Turn ``points`` into a usable (N, 3) float64 C-contiguous array, or say why it cannot be one.

    Args:
        points: array-like (N, 3), torch tensor (any device/dtype), an Open3D ``geometry.PointCloud`` (``.points``)
            or ``t.geometry.PointCloud`` (``.point.positions``, any device).
        name: what to call the cloud in error messages.
        min_points: the smallest acceptable N.

    Returns:
        (N, 3) float64 array (shares memory with ``points`` when it already is one).

    Raises:
        PointCloudError: not convertible, wrong shape, empty, fewer than ``min_points`` rows, NaN/Inf rows,
            or all points identical.
    """
    if hasattr(points, "detach") and hasattr(points, "cpu"):  # torch.Tensor, without importing torch
        points = points.detach().cpu().double().numpy()
    elif hasattr(points, "points") and not isinstance(points, np.ndarray):  # open3d.geometry.PointCloud
        points = points.points
    elif hasattr(points, "point") and hasattr(points.point, "primary_key"):  # open3d.t.geometry.PointCloud
        points = points.point.positions.cpu().numpy() if "positions" in points.point else np.zeros((0, 3))
    try:
        if np.iscomplexobj(points):
            raise TypeError("complex values")
        arr = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise PointCloudError(f"{name}: cannot be converted to a float array ({_oneline(exc)})") from None
    if arr.size == 0:
        raise PointCloudError(f"{name}: is empty (shape {arr.shape}), expected (N, 3) points")
    if arr.ndim != 2 or arr.shape[1] != 3:
        hint = ""
        if arr.ndim == 2 and arr.shape[0] == 3 and arr.shape[1] > 3:
            hint = "; the points look stored as columns: pass points.T"
        elif arr.ndim == 2 and arr.shape[1] > 3:
            hint = "; keep the coordinates with points[:, :3]"
        raise PointCloudError(f"{name}: expected shape (N, 3), got {arr.shape}{hint}")
    if arr.shape[0] < min_points:
        raise PointCloudError(f"{name}: has {arr.shape[0]} points, at least {min_points} are needed")
    if not np.isfinite(arr).all():  # flat first: counting rows is several times slower on large clouds
        bad = int(np.count_nonzero(~np.isfinite(arr).all(axis=1)))
        raise PointCloudError(f"{name}: {bad} of {arr.shape[0]} rows contain NaN/Inf; drop them first, "
                              "e.g. points[np.isfinite(points).all(axis=1)]")
    if arr.shape[0] > 1 and not (arr != arr[0]).any():
        raise PointCloudError(f"{name}: all {arr.shape[0]} points are identical ({', '.join(map(str, arr[0]))})")
    return np.ascontiguousarray(arr)


def as_points(x: Any, name: str = "points", min_points: int = 3) -> np.ndarray:
    """Path-like → :func:`read_points` then :func:`validate_points` (messages name the file); else validate.

    Returns:
        (N, 3) float64 C-contiguous array.
    """
    if isinstance(x, (str, os.PathLike)):
        return validate_points(read_points(x), name=str(Path(os.fspath(x))), min_points=min_points)
    return validate_points(x, name=name, min_points=min_points)


# --------------------------------------------------------------------------------------------- writing


def _uint8_colors(colors: Any, n: int) -> np.ndarray:
    """(N, 3) colours: floats in [0, 1] (Open3D convention) or integers in [0, 255] → (N, 3) uint8."""
    c = np.asarray(colors)
    if c.shape != (n, 3):
        raise PointCloudError(f"colors: expected shape ({n}, 3), got {c.shape}")
    if np.issubdtype(c.dtype, np.floating):
        if not (np.isfinite(c).all() and c.min(initial=0) >= 0 and c.max(initial=0) <= 1):
            raise PointCloudError("colors: float colours must be finite and in [0, 1]")
        return np.rint(c * 255).astype(np.uint8)
    if not np.issubdtype(c.dtype, np.integer) or c.min(initial=0) < 0 or c.max(initial=0) > 255:
        raise PointCloudError("colors: integer colours must be in [0, 255]")
    return c.astype(np.uint8)


def _write_ply(f: IO[bytes], pts: np.ndarray, rgb: np.ndarray | None) -> None:
    import plyfile

    fields = [("x", pts.dtype), ("y", pts.dtype), ("z", pts.dtype)]
    fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")] if rgb is not None else []
    vertex = np.empty(len(pts), dtype=fields)
    vertex["x"], vertex["y"], vertex["z"] = pts.T
    if rgb is not None:
        vertex["red"], vertex["green"], vertex["blue"] = rgb.T
    plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex")], text=False, byte_order="<").write(f)


def _write_pcd(f: IO[bytes], pts: np.ndarray, rgb: np.ndarray | None) -> None:
    size = pts.dtype.itemsize
    f.write((f"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE {size} {size} {size}\n"
             f"TYPE F F F\nCOUNT 1 1 1\nWIDTH {len(pts)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
             f"POINTS {len(pts)}\nDATA binary\n").encode("ascii"))
    f.write(pts.astype(pts.dtype.newbyteorder("<"), copy=False).tobytes())


def _text_writer(delimiter: str) -> Callable[[IO[bytes], np.ndarray, np.ndarray | None], None]:
    def write(f: IO[bytes], pts: np.ndarray, rgb: np.ndarray | None) -> None:
        digits = "%.17g" if pts.dtype == np.float64 else "%.9g"  # shortest lossless round trip
        if rgb is None:
            np.savetxt(f, pts, fmt=digits, delimiter=delimiter)
        else:
            np.savetxt(f, np.hstack([pts.astype(np.float64), rgb]), fmt=[digits] * 3 + ["%d"] * 3,
                       delimiter=delimiter)

    return write


_WRITERS = {".ply": _write_ply, ".pcd": _write_pcd, ".npy": lambda f, p, c: np.save(f, p),
            ".xyz": _text_writer(" "), ".txt": _text_writer(" "), ".csv": _text_writer(",")}


def write_points(path: PathLike, points: Any, colors: Any = None, dtype: Any = np.float64) -> None:
    """Atomically write an (N, 3) cloud (N may be 0; NaN is written as is).

    Args:
        path: ``.ply`` (binary little endian), ``.pcd`` (binary), ``.npy``, ``.xyz``/``.txt``/``.csv``.
        points: (N, 3) array-like or tensor.
        colors: optional (N, 3) RGB, floats in [0, 1] or integers in [0, 255]; stored as uint8 in ``.ply``
            and as integer columns 4-6 in text formats (not supported for ``.npy``/``.pcd``).
        dtype: coordinate precision, ``np.float64`` (lossless) or ``np.float32``.
    """
    path = Path(os.fspath(path))
    ext = path.suffix.lower()
    if ext not in _WRITERS:
        raise _fail(path, f"cannot write extension '{path.suffix}'; supported: {', '.join(POINT_WRITE_FORMATS)}")
    if np.dtype(dtype) not in (np.float32, np.float64):
        raise _fail(path, f"dtype must be float32 or float64, got {np.dtype(dtype)}")
    if hasattr(points, "detach") and hasattr(points, "cpu"):
        points = points.detach().cpu().double().numpy()
    try:
        pts = np.ascontiguousarray(points, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise PointCloudError(f"{path}: points cannot be converted to a float array ({_oneline(exc)})") from None
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise PointCloudError(f"{path}: points must have shape (N, 3), got {pts.shape}")
    rgb = None if colors is None else _uint8_colors(colors, len(pts))
    if rgb is not None and ext in (".npy", ".pcd"):
        raise _fail(path, f"colors cannot be stored in {ext}; use .ply or .xyz/.txt/.csv")
    try:
        with atomic_write(path, "wb") as f:
            _WRITERS[ext](f, pts, rgb)
    except HybridPointError:
        raise
    except Exception as exc:
        raise _fail(path, f"cannot write ({_oneline(exc)})") from None


# ------------------------------------------------------------------------------------------ transforms


def _check_transform(label: Any, T: Any) -> np.ndarray:
    """(4, 4) finite rigid transform (orthonormal R, det +1, last row 0 0 0 1) → float64 copy."""
    try:
        T = np.array(T, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise FileFormatError(f"{label}: transform is not a numeric matrix ({_oneline(exc)})") from None
    if T.shape != (4, 4):
        raise FileFormatError(f"{label}: transform must be 4x4, got shape {T.shape}")
    if not np.isfinite(T).all():
        raise FileFormatError(f"{label}: transform contains NaN/Inf")
    if np.abs(T[3] - [0, 0, 0, 1]).max() > ROTATION_TOL:
        raise FileFormatError(f"{label}: last row of the transform must be [0, 0, 0, 1], got {T[3].tolist()}")
    R = T[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > ROTATION_TOL:
        raise FileFormatError(f"{label}: rotation part is not orthonormal (max |R^T R - I| = {err:.2e} > "
                              f"{ROTATION_TOL:g})")
    if np.linalg.det(R) < 0:
        raise FileFormatError(f"{label}: rotation part is a reflection (det = -1)")
    return T


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def write_transform(path: PathLike, T: Any, extra: dict[str, Any] | None = None) -> None:
    """Atomically write a (4, 4) rigid transform mapping src into ref.

    Args:
        path: ``.txt`` (a ``# T_ref_src: maps src into ref ...`` comment line, then 4 rows of ``%.10f``;
            ``np.loadtxt`` reads it), ``.npy`` or ``.json`` (``{"transform", "convention", **extra}``).
        T: (4, 4) array-like; must pass the same checks as :func:`read_transform`.
        extra: JSON-serialisable fields added to the ``.json`` document (NumPy values are converted).
    """
    path = Path(os.fspath(path))
    ext = path.suffix.lower()
    if ext not in TRANSFORM_FORMATS:
        raise _fail(path, f"cannot write a transform as '{path.suffix}'; supported: {', '.join(TRANSFORM_FORMATS)}")
    T = _check_transform(path, T)
    if extra and ext != ".json":
        raise _fail(path, "extra fields can only be stored in a .json transform")
    if extra and {"transform", "convention"} & set(extra):
        raise _fail(path, "extra fields may not override 'transform' or 'convention'")
    try:
        if ext == ".json":
            text = json.dumps({"transform": T.tolist(), "convention": TRANSFORM_CONVENTION, **(extra or {})},
                              indent=2, default=_json_default)
            with atomic_write(path, "w") as f:
                f.write(text + "\n")
        else:
            with atomic_write(path, "wb") as f:
                if ext == ".npy":
                    np.save(f, T)
                else:
                    np.savetxt(f, T, fmt="%.10f", header=f"T_ref_src: {TRANSFORM_CONVENTION}")
    except HybridPointError:
        raise
    except Exception as exc:
        raise _fail(path, f"cannot write ({_oneline(exc)})") from None


def read_transform(path: PathLike) -> np.ndarray:
    """Read a transform written by :func:`write_transform` (or any 4x4 text / npy / json matrix).

    Returns:
        (4, 4) float64 rigid transform.

    Raises:
        FileFormatError: unreadable file, wrong shape, NaN/Inf, non-orthonormal rotation or bad last row.
    """
    path, ext = _check_readable(path, TRANSFORM_FORMATS, "transform")
    try:
        if ext == ".txt":
            T = _loadtxt(path, path, comments="#")
        elif ext == ".npy":
            _check_magic(path, b"\x93NUMPY", ".npy")
            T = np.load(path, allow_pickle=False)
        else:
            doc = json.loads(path.read_text(encoding="utf-8"))
            if isinstance(doc, dict) and "transform" not in doc:
                raise _fail(path, "JSON object has no 'transform' key")
            T = doc["transform"] if isinstance(doc, dict) else doc
    except HybridPointError:
        raise
    except Exception as exc:
        raise _fail(path, f"cannot read {ext} transform ({_oneline(exc)})") from None
    return _check_transform(path, T)
