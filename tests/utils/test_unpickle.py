"""Restricted unpickling: crafted pickles and .pth files run nothing; plain data and the real 3DMatch files load."""

from __future__ import annotations

import builtins
import glob
import os
import pickle
import zipfile

import numpy as np
import pytest
import torch

from hybridpoint.data.io import read_points
from hybridpoint.errors import FileFormatError
from hybridpoint.utils.unpickle import load_pickle, load_torch_array
from tests.conftest import DATA, require


class _System:
    """Unpickling this runs ``touch marker`` (os.system) — what a hostile file would do."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return os.system, (f"touch '{self.marker}'",)


class _Open:
    """Unpickling this creates ``marker`` through builtins.open."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return builtins.open, (self.marker, "w")


class _Eval:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return builtins.eval, (f"open({self.marker!r}, 'w')",)


PAYLOADS = [(_System, "system"), (_Open, ".open"), (_Eval, "eval")]  # open pickles as io.open


def _assert_refused(exc_info, path, name):
    message = str(exc_info.value)
    assert "\n" not in message
    assert str(path) in message and name in message and "refused" in message


@pytest.mark.parametrize("protocol", [0, 2, 4, 5])
@pytest.mark.parametrize("payload,name", PAYLOADS)
def test_crafted_pickle_runs_nothing(tmp_path, protocol, payload, name):
    marker = tmp_path / "marker"
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps([{"pcd0": "a.pth", "x": payload(marker)}], protocol=protocol))
    with pytest.raises(FileFormatError) as err:
        load_pickle(path)
    _assert_refused(err, path, name)
    assert not marker.exists()


@pytest.mark.parametrize("payload,name", PAYLOADS)
def test_crafted_pth_runs_nothing(tmp_path, payload, name):
    marker = tmp_path / "marker"
    path = tmp_path / "evil.pth"
    torch.save({"points": np.random.rand(100, 3), "x": payload(marker)}, path)
    with pytest.raises(FileFormatError) as err:
        load_torch_array(path)
    _assert_refused(err, path, name)
    with pytest.raises(FileFormatError, match="refused"):
        read_points(path)
    assert not marker.exists()


@pytest.mark.parametrize("protocol", [0, 2, 4, 5])
def test_plain_types_and_numpy_round_trip(tmp_path, protocol):
    data = [{"scene_name": "kitchen", "frag_id0": np.int64(3), "overlap": np.float64(0.5), "flag": True,
             "rotation": np.eye(3), "translation": np.arange(3, dtype=np.float32), "ids": {1, 2}, "blob": b"\x00\xff",
             "none": None, "frozen": frozenset({"a"}), "z": 1 + 2j, "nested": (1, [2.5, "x"]),
             "fields": np.zeros(2, dtype=[("x", "f4"), ("y", "i8")]), "objects": np.array([None, "a"], dtype=object),
             "type": np.float32, "when": np.datetime64("2020-01-01")}]
    path = tmp_path / "ok.pkl"
    path.write_bytes(pickle.dumps(data, protocol=protocol))
    loaded = load_pickle(path)
    assert pickle.dumps(loaded, protocol=4) == pickle.dumps(pickle.loads(path.read_bytes()), protocol=4)
    assert loaded[0]["ids"] == {1, 2} and loaded[0]["blob"] == b"\x00\xff" and loaded[0]["type"] is np.float32
    np.testing.assert_array_equal(loaded[0]["fields"], data[0]["fields"])


def test_numpy_1_module_names_load(tmp_path):
    """NumPy 1.x wrote ``numpy.core.multiarray`` (the official metadata); NumPy 2 writes ``numpy._core``."""
    blob = pickle.dumps({"rotation": np.eye(3), "overlap": np.float64(0.25)}, protocol=2)
    assert b"numpy._core" in blob
    path = tmp_path / "np1.pkl"
    path.write_bytes(blob.replace(b"numpy._core", b"numpy.core"))
    loaded = load_pickle(path)
    np.testing.assert_array_equal(loaded["rotation"], np.eye(3))
    assert loaded["overlap"] == 0.25


def test_bytes_codec_is_latin1_only(tmp_path):
    path = tmp_path / "codec.pkl"
    path.write_bytes(pickle.dumps(b"\x00\xfe", protocol=2).replace(b"latin1", b"rot13_"))  # same length
    with pytest.raises(FileFormatError, match="not a readable"):
        load_pickle(path)


@pytest.mark.parametrize("content", [b"", b"not a pickle", pickle.dumps([1, 2, 3])[:-3]])
def test_unreadable_pickles_are_one_line(tmp_path, content):
    path = tmp_path / "bad.pkl"
    path.write_bytes(content)
    with pytest.raises(FileFormatError, match="not a readable") as err:
        load_pickle(path, "metadata pickle")
    assert "\n" not in str(err.value) and str(path) in str(err.value)


def test_pth_of_tensors_and_numeric_arrays_load(tmp_path):
    points = np.random.default_rng(0).random((50, 3))
    for name, obj in [("f64", points), ("f32", points.astype(np.float32)), ("i32", (points * 100).astype(np.int32)),
                      ("tensor", torch.from_numpy(points)), ("dict", {"points": torch.from_numpy(points)})]:
        torch.save(obj, tmp_path / f"{name}.pth")
        np.testing.assert_allclose(read_points(tmp_path / f"{name}.pth"), np.asarray(obj if name != "dict" else points,
                                                                                    dtype=np.float64))


def test_corrupt_pth_is_one_line(tmp_path):
    path = tmp_path / "bad.pth"
    path.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(FileFormatError, match="not a readable .pth") as err:
        load_torch_array(path)
    assert "\n" not in str(err.value)


def test_real_3dmatch_fragments_load():
    frags = sorted(glob.glob(str(require(DATA / "3dmatch_mini" / "data" / "test") / "*" / "cloud_bin_*.pth")))
    assert frags
    for frag in frags:
        with zipfile.ZipFile(frag) as z:  # torch.save'd float64 NumPy arrays, as in the official release
            assert any(n.endswith("data.pkl") for n in z.namelist())
        points = load_torch_array(frag)
        assert isinstance(points, np.ndarray) and points.dtype == np.float64 and points.shape[1] == 3
        np.testing.assert_array_equal(points, torch.load(frag, weights_only=False))  # a trusted file: the reference


@pytest.mark.parametrize("folder", ["3dmatch_mini/metadata", "3dmatch_metadata", "kitti_metadata"])
def test_official_metadata_pickles_load(folder):
    files = sorted(glob.glob(str(require(DATA / folder) / "*.pkl")))
    assert files
    for path in files:
        with open(path, "rb") as f:
            expected = pickle.load(f)  # trusted files: the reference
        assert pickle.dumps(load_pickle(path), protocol=4) == pickle.dumps(expected, protocol=4)
