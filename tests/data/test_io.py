"""Point-cloud / transform I/O: round trips against independent writers, every error path, validation."""

from __future__ import annotations

import errno
import json
import sys
from pathlib import Path

import numpy as np
import plyfile
import pytest
import torch

from hybridpoint.data.io import (
    POINT_READ_FORMATS,
    as_points,
    read_points,
    read_transform,
    validate_points,
    write_points,
    write_transform,
)
from hybridpoint.errors import FileFormatError, PointCloudError
from tests.conftest import DATA, require

RNG = np.random.default_rng(7)
PTS = RNG.uniform(-5.0, 5.0, size=(257, 3))  # float64, not exactly representable in float32
PTS32 = PTS.astype(np.float32)


def one_line_error(exc_type: type[Exception], fn, path: Path | str, *args, **kwargs) -> str:
    """Call ``fn`` expecting ``exc_type``; check the message is one line starting with the path."""
    with pytest.raises(exc_type) as info:
        fn(*args, **kwargs)
    msg = str(info.value)
    assert "\n" not in msg, msg
    assert msg.startswith(str(path)), msg
    err = info.value  # no chained library traceback: raised fresh or ``from None``
    assert err.__cause__ is None and (err.__context__ is None or err.__suppress_context__), repr(err.__context__)
    return msg


def rotation(seed: int) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def rigid(seed: int = 0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rotation(seed), [0.5, -1.25, 3.0]
    return T


# ----------------------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("ext", [".ply", ".pcd", ".npy", ".xyz", ".txt", ".csv", ".PLY"])
def test_write_read_round_trip_is_lossless(tmp_path, ext):
    path = tmp_path / f"cloud{ext}"
    write_points(path, PTS)
    out = read_points(path)
    assert out.dtype == np.float64 and out.shape == PTS.shape and out.flags.c_contiguous
    np.testing.assert_array_equal(out, PTS)  # float64 binary and %.17g text are exact


@pytest.mark.parametrize("ext", [".ply", ".pcd", ".npy"])
def test_zero_points_round_trip(tmp_path, ext):
    write_points(tmp_path / f"z{ext}", np.zeros((0, 3)))
    assert read_points(tmp_path / f"z{ext}").shape == (0, 3)
    one_line_error(PointCloudError, as_points, tmp_path / f"z{ext}", tmp_path / f"z{ext}")


@pytest.mark.parametrize("ext", [".ply", ".pcd"])
def test_float32_write(tmp_path, ext):
    write_points(tmp_path / f"c{ext}", PTS, dtype=np.float32)
    np.testing.assert_array_equal(read_points(tmp_path / f"c{ext}"), PTS32.astype(np.float64))


def test_written_ply_is_standard_binary_with_colors(tmp_path):
    colors = RNG.random((len(PTS), 3))
    write_points(tmp_path / "c.ply", PTS, colors=colors)
    ply = plyfile.PlyData.read(str(tmp_path / "c.ply"))  # independent reader
    assert not ply.text and ply.byte_order == "<"
    v = ply["vertex"].data
    np.testing.assert_array_equal(np.stack([v["x"], v["y"], v["z"]], 1), PTS)
    assert v["red"].dtype == np.uint8
    np.testing.assert_array_equal(np.stack([v["red"], v["green"], v["blue"]], 1), np.rint(colors * 255))
    np.testing.assert_array_equal(read_points(tmp_path / "c.ply"), PTS)


def test_text_colors_are_integer_columns(tmp_path):
    colors = RNG.integers(0, 256, size=(len(PTS), 3))
    write_points(tmp_path / "c.xyz", PTS, colors=colors)
    table = np.loadtxt(tmp_path / "c.xyz")
    np.testing.assert_array_equal(table[:, 3:], colors)
    np.testing.assert_array_equal(read_points(tmp_path / "c.xyz"), PTS)


def _plyfile_vertices() -> np.ndarray:
    v = np.empty(len(PTS), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("nx", "f4"), ("red", "u1")])
    v["x"], v["y"], v["z"] = PTS32.T
    v["nx"], v["red"] = 1.0, 200
    return v


@pytest.mark.parametrize("text,byte_order", [(True, "="), (False, "<"), (False, ">")])
def test_ply_written_by_plyfile(tmp_path, text, byte_order):
    path = tmp_path / "p.ply"
    plyfile.PlyData([plyfile.PlyElement.describe(_plyfile_vertices(), "vertex")], text=text,
                    byte_order=byte_order).write(str(path))
    np.testing.assert_array_equal(read_points(path), PTS32.astype(np.float64))


@pytest.mark.parametrize("text", [True, False])
@pytest.mark.parametrize("faces_first", [True, False])
def test_ply_mesh_with_faces(tmp_path, text, faces_first):
    """Faces after the vertices are skipped; faces before them (rare) are skipped by row or via plyfile."""
    faces = np.empty(3, dtype=[("vertex_indices", "O")])
    faces["vertex_indices"] = [np.array([0, 1, 2]), np.array([2, 3, 4, 5]), np.array([1, 2, 3])]
    elements = [plyfile.PlyElement.describe(_plyfile_vertices(), "vertex"),
                plyfile.PlyElement.describe(faces, "face")]
    path = tmp_path / "mesh.ply"
    plyfile.PlyData(elements[::-1] if faces_first else elements, text=text).write(str(path))
    np.testing.assert_array_equal(read_points(path), PTS32.astype(np.float64))


def _pcd_header(fields, size, kind, count, n, data, extra="") -> bytes:
    return (f"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {fields}\nSIZE {size}\n"
            f"TYPE {kind}\nCOUNT {count}\nWIDTH {n}\nHEIGHT 1\n{extra}VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\n"
            f"DATA {data}\n").encode()


def test_pcd_ascii_hand_written(tmp_path):
    """PCL-style ascii: x y z + packed rgb + a 2-count field, NaN row kept as is."""
    n = len(PTS)
    rows = "".join(f"{x:.17g} {y:.17g} {z:.17g} 4.2108e+06 7 8\n" for x, y, z in PTS)
    path = tmp_path / "a.pcd"
    path.write_bytes(_pcd_header("x y z rgb h", "4 4 4 4 4", "F F F F I", "1 1 1 1 2", n, "ascii")
                     + rows.encode())
    np.testing.assert_array_equal(read_points(path), PTS)
    nan_path = tmp_path / "nan.pcd"
    nan_path.write_bytes(_pcd_header("x y z", "4 4 4", "F F F", "1 1 1", 2, "ascii") + b"nan nan nan\n1 2 3\n")
    out = read_points(nan_path)
    assert np.isnan(out[0]).all() and out[1].tolist() == [1, 2, 3]


def test_pcd_binary_hand_written(tmp_path):
    """Binary PCD with a leading int field, PCL '_' padding and a float64 z: all offsets must line up."""
    n = len(PTS)
    rec = np.zeros(n, dtype=[("label", "<u2"), ("x", "<f4"), ("_a", "u1", (3,)), ("y", "<f4"), ("z", "<f8"),
                             ("_b", "u1")])
    rec["label"], rec["x"], rec["y"], rec["z"], rec["_a"] = 9, PTS32[:, 0], PTS32[:, 1], PTS[:, 2], 255
    path = tmp_path / "b.pcd"
    path.write_bytes(_pcd_header("label x _ y z _", "2 4 1 4 8 1", "U F U F F U", "1 1 3 1 1 1", n, "binary")
                     + rec.tobytes())
    expected = np.stack([PTS32[:, 0], PTS32[:, 1], PTS[:, 2]], 1).astype(np.float64)
    np.testing.assert_array_equal(read_points(path), expected)


def test_npy_npz_variants(tmp_path):
    np.save(tmp_path / "a.npy", np.hstack([PTS32, np.ones((len(PTS), 2), np.float32)]))  # (N, 5) float32
    np.testing.assert_array_equal(read_points(tmp_path / "a.npy"), PTS32.astype(np.float64))
    structured = np.zeros(len(PTS), dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("i", "f4")])
    structured["x"], structured["y"], structured["z"] = PTS.T
    np.save(tmp_path / "s.npy", structured)
    np.testing.assert_array_equal(read_points(tmp_path / "s.npy"), PTS)
    np.savez(tmp_path / "k.npz", colors=np.zeros((3, 3)), points=PTS)
    np.savez(tmp_path / "a0.npz", PTS)
    np.savez(tmp_path / "one.npz", xyz=PTS)
    for name in ("k.npz", "a0.npz", "one.npz"):
        np.testing.assert_array_equal(read_points(tmp_path / name), PTS)


@pytest.mark.parametrize("kind", ["numpy", "tensor", "dict"])
def test_pth(tmp_path, kind):
    obj = {"numpy": PTS, "tensor": torch.from_numpy(PTS32), "dict": {"points": PTS, "feats": np.ones(3)}}[kind]
    torch.save(obj, tmp_path / "f.pth")
    expected = PTS32.astype(np.float64) if kind == "tensor" else PTS
    np.testing.assert_array_equal(read_points(tmp_path / "f.pth"), expected)


def test_kitti_bin(tmp_path):
    scan = np.hstack([PTS32, RNG.random((len(PTS), 1), dtype=np.float32)])
    scan.tofile(tmp_path / "000000.bin")
    out = read_points(tmp_path / "000000.bin")
    np.testing.assert_array_equal(out, PTS32.astype(np.float64))
    assert out.flags.c_contiguous


def test_text_variants(tmp_path):
    body = "\n".join(f"{x:.17g}, {y:.17g},{z:.17g}, 0.5" for x, y, z in PTS)
    (tmp_path / "h.csv").write_text("# exported\nx,y,z,intensity\n" + body + "\n")
    np.testing.assert_array_equal(read_points(tmp_path / "h.csv"), PTS)
    body = "\n".join(f"{x:.17g}\t{y:.17g}   {z:.17g} 1 2 3  # c" for x, y, z in PTS)
    (tmp_path / "w.txt").write_text("# comment\n\n" + body)
    np.testing.assert_array_equal(read_points(tmp_path / "w.txt"), PTS)


@pytest.mark.parametrize("ext", [".las", ".laz"])
def test_las_laz(tmp_path, ext):
    laspy = pytest.importorskip("laspy")
    if ext == ".laz" and not laspy.LazBackend.detect_available():
        pytest.skip("no LAZ backend (lazrs / laszip) installed")
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales, header.offsets = np.array([1e-3] * 3), np.array([100.0, 200.0, 0.0])
    las = laspy.LasData(header)
    pts = PTS + [100.0, 200.0, 0.0]
    las.x, las.y, las.z = pts.T
    las.write(tmp_path / f"c{ext}")
    # LAS stores integers at the 1 mm scale: rounding error is at most half a step (plus float slack).
    np.testing.assert_allclose(read_points(tmp_path / f"c{ext}"), pts, rtol=0, atol=5e-4 + 1e-9)


def test_real_3dmatch_fragment_and_kitti_scan():
    frag = require(DATA / "3dmatch_mini") / "data/test/7-scenes-redkitchen/cloud_bin_0.pth"
    scan = require(DATA / "kitti_scans/000000.bin")
    pts = as_points(frag)
    np.testing.assert_array_equal(pts, torch.load(frag, weights_only=False))
    assert pts.shape[0] > 10_000
    # fragments are on a 2.5 cm grid with one point per cell
    assert len(np.unique(np.floor(pts / 0.025), axis=0)) == len(pts)
    velo = as_points(scan)
    assert velo.shape == (scan.stat().st_size // 16, 3)
    np.testing.assert_array_equal(velo, np.fromfile(scan, np.float32).reshape(-1, 4)[:, :3])
    assert 5 < np.linalg.norm(velo, axis=1).mean() < 50  # metres: an HDL-64 scan, not garbage floats


# ----------------------------------------------------------------------------------------- read errors


def test_missing_directory_unknown(tmp_path):
    one_line_error(FileFormatError, read_points, tmp_path / "nope.ply", tmp_path / "nope.ply")
    (tmp_path / "dir.ply").mkdir()
    assert "directory" in one_line_error(FileFormatError, read_points, tmp_path / "dir.ply", tmp_path / "dir.ply")
    (tmp_path / "c.obj").write_text("v 1 2 3\n")
    msg = one_line_error(FileFormatError, read_points, tmp_path / "c.obj", tmp_path / "c.obj")
    assert all(ext in msg for ext in POINT_READ_FORMATS)
    (tmp_path / "noext").write_text("1 2 3\n")
    assert "no extension" in one_line_error(FileFormatError, read_points, tmp_path / "noext", tmp_path / "noext")


@pytest.mark.parametrize("ext", POINT_READ_FORMATS)
def test_empty_file(tmp_path, ext):
    path = tmp_path / f"empty{ext}"
    path.touch()
    assert "empty" in one_line_error(FileFormatError, read_points, path, path)


@pytest.mark.parametrize("ext", POINT_READ_FORMATS)
def test_garbage_file(tmp_path, ext):
    path = tmp_path / f"garbage{ext}"
    path.write_bytes(np.random.default_rng(3).bytes(1001))  # 1001: not a multiple of 16 for .bin
    one_line_error(FileFormatError, read_points, path, path)


def test_garbage_text_messages(tmp_path):
    (tmp_path / "words.txt").write_text("x y z\nhello world again\n")
    one_line_error(FileFormatError, read_points, tmp_path / "words.txt", tmp_path / "words.txt")
    (tmp_path / "ragged.xyz").write_text("1 2 3\n4 5\n")
    one_line_error(FileFormatError, read_points, tmp_path / "ragged.xyz", tmp_path / "ragged.xyz")
    (tmp_path / "two.csv").write_text("1,2\n3,4\n")
    assert "(2, 2)" in one_line_error(FileFormatError, read_points, tmp_path / "two.csv", tmp_path / "two.csv")
    (tmp_path / "comments.txt").write_text("# only\n\n")
    one_line_error(FileFormatError, read_points, tmp_path / "comments.txt", tmp_path / "comments.txt")


@pytest.mark.parametrize("ext", [".ply", ".pcd", ".npy"])
def test_truncated_binary(tmp_path, ext):
    path = tmp_path / f"t{ext}"
    write_points(path, PTS)
    path.write_bytes(path.read_bytes()[:-100])
    msg = one_line_error(FileFormatError, read_points, path, path)
    assert ext == ".npy" or "truncated" in msg


def test_truncated_kitti_bin(tmp_path):
    path = tmp_path / "t.bin"
    path.write_bytes(PTS32.tobytes()[:-4])
    assert "truncated" in one_line_error(FileFormatError, read_points, path, path)


@pytest.mark.parametrize("ext", [".ply", ".pcd"])
def test_truncated_ascii(tmp_path, ext):
    path = tmp_path / f"t{ext}"
    if ext == ".ply":
        plyfile.PlyData([plyfile.PlyElement.describe(_plyfile_vertices(), "vertex")], text=True).write(str(path))
    else:
        path.write_bytes(_pcd_header("x y z", "8 8 8", "F F F", "1 1 1", len(PTS), "ascii")
                         + "".join(f"{x} {y} {z}\n" for x, y, z in PTS).encode())
    lines = path.read_bytes().splitlines(keepends=True)
    path.write_bytes(b"".join(lines[:-5]))
    assert "truncated" in one_line_error(FileFormatError, read_points, path, path)


def test_ply_and_pcd_header_problems(tmp_path):
    cases = {
        "novertex.ply": b"ply\nformat binary_little_endian 1.0\nelement face 0\nend_header\n",
        "noxyz.ply": b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float a\nend_header\n1\n",
        "badfmt.ply": b"ply\nformat weird 1.0\nelement vertex 1\nproperty float x\nend_header\n",
        "badtype.ply": b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty quad x\n"
                       b"property float y\nproperty float z\nend_header\n" + bytes(40),
        "noend.ply": b"ply\nformat ascii 1.0\nelement vertex 1\n",
        "nodata.pcd": b"VERSION 0.7\nFIELDS x y z\n",
        "noxyz.pcd": _pcd_header("a b c", "4 4 4", "F F F", "1 1 1", 1, "binary") + bytes(12),
        "badtype.pcd": _pcd_header("x y z", "4 4 4", "F F Q", "1 1 1", 1, "binary") + bytes(12),
        "badsize.pcd": _pcd_header("x y z", "4 4 3", "F F F", "1 1 1", 1, "binary") + bytes(12),
        "badpoints.pcd": _pcd_header("x y z", "4 4 4", "F F F", "1 1 1", "many", "binary") + bytes(12),
    }
    for name, content in cases.items():
        (tmp_path / name).write_bytes(content)
        one_line_error(FileFormatError, read_points, tmp_path / name, tmp_path / name)


def test_pcd_binary_compressed_is_unsupported(tmp_path):
    path = tmp_path / "c.pcd"
    path.write_bytes(_pcd_header("x y z", "4 4 4", "F F F", "1 1 1", 10, "binary_compressed") + bytes(64))
    assert "unsupported" in one_line_error(FileFormatError, read_points, path, path)


def test_container_content_problems(tmp_path):
    np.savez(tmp_path / "many.npz", a=PTS, b=PTS)
    np.save(tmp_path / "flat.npy", PTS.ravel())
    np.save(tmp_path / "str.npy", np.array([["a", "b", "c"]]))
    torch.save({"xyz": PTS}, tmp_path / "nokey.pth")
    torch.save([1, 2, 3], tmp_path / "list.pth")
    for name in ("many.npz", "flat.npy", "str.npy", "nokey.pth", "list.pth"):
        one_line_error(FileFormatError, read_points, tmp_path / name, tmp_path / name)


def test_missing_laspy_and_laz_backend(tmp_path, monkeypatch):
    laspy = pytest.importorskip("laspy")
    if not laspy.LazBackend.detect_available():
        pytest.skip("no LAZ backend (lazrs / laszip) installed")
    header = laspy.LasHeader(point_format=3, version="1.2")
    las = laspy.LasData(header)
    las.x, las.y, las.z = PTS.T
    las.write(tmp_path / "c.laz")
    monkeypatch.setattr(laspy.LazBackend, "is_available", lambda self: False)
    assert "lazrs" in one_line_error(FileFormatError, read_points, tmp_path / "c.laz", tmp_path / "c.laz")
    monkeypatch.setitem(sys.modules, "laspy", None)  # import laspy now raises ImportError
    assert "laspy" in one_line_error(FileFormatError, read_points, tmp_path / "c.laz", tmp_path / "c.laz")


# ------------------------------------------------------------------------------------------ validation


def test_validate_converts_inputs():
    out = validate_points(PTS)
    assert out is PTS  # already float64 C-contiguous: no copy
    strided = np.asfortranarray(PTS32)
    out = validate_points(strided)
    assert out.dtype == np.float64 and out.flags.c_contiguous
    np.testing.assert_array_equal(out, PTS32)
    tensor = torch.from_numpy(PTS32).requires_grad_(True)
    np.testing.assert_array_equal(validate_points(tensor), PTS32)
    np.testing.assert_array_equal(validate_points(PTS.tolist()), PTS)

    class FakeO3D:  # duck-typed open3d.geometry.PointCloud
        points = PTS.tolist()

    np.testing.assert_array_equal(validate_points(FakeO3D()), PTS)


def test_validate_nan_rows():
    bad = PTS.copy()
    bad[[3, 10], 1] = np.nan
    bad[20, 0] = np.inf
    msg = one_line_error(PointCloudError, validate_points, "ref", bad, name="ref")
    assert f"3 of {len(PTS)} rows" in msg and "isfinite" in msg


@pytest.mark.parametrize("value,fragment", [
    (np.zeros((0, 3)), "empty"),
    ([], "empty"),
    (np.ones((5, 4)), "points[:, :3]"),
    (np.ones((3, 50)), "points.T"),
    (np.ones(3), "(3,)"),
    (np.ones((2, 3, 3)), "(2, 3, 3)"),
    (np.array([[0.0, 0, 0], [1, 1, 1]]), "at least 3"),
    (np.tile([1.0, 2.0, 3.0], (10, 1)), "identical"),
    ([[1, 2, 3], [4, 5]], "cannot be converted"),
    (np.ones((4, 3)) * 1j, "cannot be converted"),
    ("abc", "cannot be converted"),
])
def test_validate_rejects(value, fragment):
    msg = one_line_error(PointCloudError, validate_points, "src", value, name="src")
    assert fragment in msg, msg


def test_validate_min_points_and_single_point():
    assert validate_points([[1.0, 2.0, 3.0]], min_points=1).shape == (1, 3)  # one point is not "identical"
    one_line_error(PointCloudError, validate_points, "points", PTS, min_points=len(PTS) + 1)


def test_as_points(tmp_path):
    path = tmp_path / "c.npy"
    bad = PTS.copy()
    bad[0] = np.nan
    np.save(path, bad)
    assert "1 of" in one_line_error(PointCloudError, as_points, path, path)
    assert "1 of" in one_line_error(PointCloudError, as_points, str(path), str(path))
    np.testing.assert_array_equal(as_points(PTS, "ref"), PTS)
    one_line_error(FileFormatError, as_points, tmp_path / "missing.ply", tmp_path / "missing.ply")


# ------------------------------------------------------------------------------------ writing, atomic


def _leftovers(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir() if p.name.endswith(".tmp"))


def test_write_errors(tmp_path, monkeypatch):
    missing_dir = tmp_path / "no" / "such" / "c.ply"
    assert "does not exist" in one_line_error(FileFormatError, write_points, missing_dir, missing_dir, PTS)
    (tmp_path / "d.ply").mkdir()
    one_line_error(FileFormatError, write_points, tmp_path / "d.ply", tmp_path / "d.ply", PTS)
    one_line_error(FileFormatError, write_points, tmp_path / "c.obj", tmp_path / "c.obj", PTS)
    one_line_error(PointCloudError, write_points, tmp_path / "c.ply", tmp_path / "c.ply", np.ones((3, 4)))
    one_line_error(PointCloudError, write_points, tmp_path / "c.ply", tmp_path / "c.ply", [["a", "b", "c"]])
    one_line_error(FileFormatError, write_points, tmp_path / "c.npy", tmp_path / "c.npy", PTS,
                   colors=np.zeros((len(PTS), 3)))
    with pytest.raises(PointCloudError):
        write_points(tmp_path / "c.ply", PTS, colors=np.full((len(PTS), 3), 2.0))
    with pytest.raises(PointCloudError):
        write_points(tmp_path / "c.ply", PTS, colors=np.zeros((2, 3)))
    # a library failure mid-write leaves the existing file intact and no temporary file
    path = tmp_path / "c.ply"
    write_points(path, PTS[:10])
    before = path.read_bytes()

    def explode(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(plyfile.PlyData, "write", explode)
    assert "No space" in one_line_error(FileFormatError, write_points, path, path, PTS)
    assert path.read_bytes() == before and _leftovers(tmp_path) == []


# -------------------------------------------------------------------------------------------- transforms


@pytest.mark.parametrize("ext", [".txt", ".npy", ".json"])
def test_transform_round_trip(tmp_path, ext):
    T = rigid(1)
    write_transform(tmp_path / f"T{ext}", T)
    out = read_transform(tmp_path / f"T{ext}")
    assert out.shape == (4, 4) and out.dtype == np.float64
    # %.10f rounds to 5e-11; .npy and JSON (repr floats) are exact
    np.testing.assert_allclose(out, T, rtol=0, atol=5e-11 if ext == ".txt" else 0)


def test_transform_text_and_json_layout(tmp_path):
    T = rigid(2)
    write_transform(tmp_path / "T.txt", T)
    header, *rows = (tmp_path / "T.txt").read_text().splitlines()
    assert header == "# T_ref_src: maps src into ref (ref = R @ src + t)"  # the direction, a comment np.loadtxt skips
    np.testing.assert_allclose(np.loadtxt(tmp_path / "T.txt"), T, rtol=0, atol=5e-11)
    assert len(rows) == 4 and all(len(r.split()) == 4 for r in rows) and rows[3].split() == [
        "0.0000000000", "0.0000000000", "0.0000000000", "1.0000000000"]
    write_transform(tmp_path / "T.json", T, extra={"rmse": np.float32(0.25), "pair": [1, 2],
                                                   "inliers": np.arange(3)})
    doc = json.loads((tmp_path / "T.json").read_text())
    assert doc["convention"] == "maps src into ref (ref = R @ src + t)"
    assert doc["transform"] == T.tolist() and doc["rmse"] == 0.25 and doc["inliers"] == [0, 1, 2]
    (tmp_path / "bare.json").write_text(json.dumps(T.tolist()))
    np.testing.assert_array_equal(read_transform(tmp_path / "bare.json"), T)


def test_bad_transforms(tmp_path):
    T = rigid(3)
    scaled, shifted_row, nan, reflect = T.copy(), T.copy(), T.copy(), T.copy()
    scaled[:3, :3] *= 1.001  # R^T R - I ≈ 2e-3 > 1e-4
    shifted_row[3, 0] = 0.5
    nan[0, 3] = np.nan
    reflect[:3, 0] *= -1
    for name, M, fragment in [("scaled", scaled, "orthonormal"), ("row", shifted_row, "last row"),
                              ("nan", nan, "NaN"), ("reflect", reflect, "reflection"),
                              ("shape", T[:3], "4x4")]:
        path = tmp_path / f"{name}.npy"
        np.save(path, M)
        assert fragment in one_line_error(FileFormatError, read_transform, path, path)
        # the writer refuses what the reader would refuse, and creates nothing
        out = tmp_path / f"w_{name}.txt"
        assert fragment in one_line_error(FileFormatError, write_transform, out, out, M)
        assert not out.exists()
    tiny = T.copy()
    tiny[:3, :3] += 1e-6  # inside the 1e-4 tolerance (e.g. a float32 round trip)
    np.save(tmp_path / "tiny.npy", tiny)
    np.testing.assert_array_equal(read_transform(tmp_path / "tiny.npy"), tiny)


def test_transform_file_errors(tmp_path):
    cases = {"garbage.txt": "1 2 3\nhello\n", "short.txt": "1 0 0 0\n0 1 0 0\n0 0 1 0\n",
             "nokey.json": '{"T": []}', "broken.json": '{"transform": [[1, 0', "strings.json": '[["a"]]'}
    for name, text in cases.items():
        (tmp_path / name).write_text(text)
        one_line_error(FileFormatError, read_transform, tmp_path / name, tmp_path / name)
    (tmp_path / "garbage.npy").write_bytes(b"not numpy")
    (tmp_path / "empty.txt").touch()
    (tmp_path / "dir.json").mkdir()
    for name in ("garbage.npy", "empty.txt", "dir.json", "missing.txt", "T.yaml"):
        one_line_error(FileFormatError, read_transform, tmp_path / name, tmp_path / name)
    for args in [("T.yaml", rigid()), ("T.txt", rigid(), {"a": 1}), ("T.json", rigid(), {"transform": 1}),
                 ("T.json", rigid(), {"obj": object()})]:
        path = tmp_path / args[0]
        one_line_error(FileFormatError, write_transform, path, path, *args[1:])
    assert not (tmp_path / "T.json").exists()
