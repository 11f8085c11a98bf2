"""The CLI with hostile or mistaken input (issue #13): crafted files run nothing, bad options are one line, exit 2."""

from __future__ import annotations

import os
import pickle

import numpy as np
import pytest
import torch

from tests.helpers import assert_one_line_error, run, write_room_pair


class _Payload:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return os.system, (f"touch '{self.marker}'",)


@pytest.fixture(scope="module")
def hostile(tmp_path_factory):
    d = tmp_path_factory.mktemp("hostile")
    write_room_pair(d)
    torch.save({"points": np.random.rand(100, 3), "x": _Payload(d / "marker")}, d / "evil.pth")
    with open(d / "evil.pkl", "wb") as f:
        pickle.dump([{"scene_name": "a", "x": _Payload(d / "marker")}], f)
    (d / "data").mkdir()
    return d


@pytest.mark.parametrize("args", [
    ["register", "{d}/evil.pth", "{d}/ref.ply", "--device", "cpu"],
    ["inspect", "{d}/evil.pth"],
    ["evaluate", "-b", "3DMatch", "--data", "{d}/data", "--metadata", "{d}/evil.pkl", "-o", "{d}/out",
     "--device", "cpu"],
])
def test_crafted_files_run_nothing(hostile, args):
    proc = run(*[a.format(d=hostile) for a in args])
    assert_one_line_error(proc, "refused to unpickle", "posix.system" if os.name == "posix" else "system")
    assert not (hostile / "marker").exists()


@pytest.mark.parametrize("value", ["nan", "inf", "-1", "0"])
def test_bad_scale_is_one_line(hostile, value):
    proc = run("register", hostile / "src.ply", hostile / "ref.ply", "--scale", value, "--device", "cpu")
    assert_one_line_error(proc, "scale must be a finite number > 0")


@pytest.mark.skipif(torch.cuda.device_count() >= 8, reason="this machine has a cuda:7")
def test_missing_cuda_device_is_one_line(hostile):
    proc = run("register", hostile / "src.ply", hostile / "ref.ply", "--device", "cuda:7")
    assert_one_line_error(proc, "cuda:7")


@pytest.mark.parametrize("value", ["0", "-2", "many"])
def test_bad_max_passes_is_one_line(hostile, value):
    proc = run("register", hostile / "src.ply", hostile / "ref.ply", "--max-passes", value, "--device", "cpu")
    assert_one_line_error(proc, "--max-passes", "register --help")


@pytest.mark.parametrize("value", ["0", "-2", "soon", "inf", "nan"])
def test_bad_search_time_limit_is_one_line(hostile, value):
    proc = run("register", hostile / "src.ply", hostile / "ref.ply", "--search-time-limit", value, "--device", "cpu")
    assert_one_line_error(proc, "--search-time-limit", "register --help")


@pytest.mark.parametrize("args, needle", [
    (["regster"], "No such command 'regster'"),
    (["register"], "Missing argument"),
    (["register", "a.ply", "b.ply", "--bogus"], "No such option: --bogus"),
    (["register", "a.ply", "b.ply", "--scale", "big"], "--scale"),
])
def test_usage_errors_are_one_line(args, needle):
    """What the option parser refuses (click's framed usage block by default) is one line too, exit 2."""
    assert_one_line_error(run(*args), needle)
