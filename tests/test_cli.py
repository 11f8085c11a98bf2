"""The CLI as a user runs it: a subprocess per command, including the error paths (one line, exit 2)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from hybridpoint.data.io import write_points
from tests.conftest import REPO
from tests.helpers import assert_one_line_error, room_pair, run, tiny_checkpoint, write_room_pair

COMMANDS = ["register", "register-many", "evaluate", "evaluate-logs", "train", "visualize", "inspect", "info"]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    _, ref, T = write_room_pair(d)
    np.savetxt(d / "T.txt", T)
    tiny_checkpoint(d / "tiny.safetensors")
    (d / "empty.ply").write_bytes(b"")
    write_points(d / "two.xyz", np.array([[0.0, 0, 0], [1.0, 1, 1]]))
    nan = ref.copy()
    nan[5] = np.nan
    write_points(d / "nan.xyz", nan)
    (d / "garbage.ply").write_bytes(b"ply\nformat nonsense\n")
    (d / "wrong.pth.tar").write_bytes(b"not a checkpoint")
    (d / "cloud.foo").write_text("1 2 3\n")
    np.arange(4 * 100 + 1, dtype=np.float32).tofile(d / "truncated.bin")  # not a multiple of 16 bytes
    inf = ref.copy()
    inf[7, 1] = np.inf
    write_points(d / "inf.npy", inf)
    return d


@pytest.mark.parametrize("command", COMMANDS)
def test_help_of_every_command(command):
    proc = run(command, "--help", check_code=0)
    assert "Usage" in proc.stdout
    assert command in proc.stdout


def test_version_and_help_do_not_import_torch():
    assert run("--version", check_code=0).stdout.strip().startswith("hybridpoint 0.")
    code = ("import sys, hybridpoint.cli as c\n"
            "try:\n    c.main(['--help'])\nexcept SystemExit as e:\n    assert e.code == 0, e.code\n"
            "assert 'torch' not in sys.modules, 'torch imported'")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "register-many" in proc.stdout and "Exit codes" in proc.stdout


def test_info_json():
    data = json.loads(run("info", "--json", check_code=0).stdout)
    assert "3dmatch" in data["presets"] and "kitti" in data["presets"]
    assert set(data["models"]) == {"indoor", "outdoor"}


@pytest.mark.parametrize("name", ["T.log", "T.LOG"])
def test_register_writes_a_log_trajectory(files, tmp_path, name):
    from hybridpoint.evaluation.logs import read_log

    run("register", files / "src.ply", files / "ref.ply", "--weights", files / "tiny.safetensors", "-o",
        tmp_path / name)
    (entry,) = read_log(tmp_path / name)
    assert (entry.i, entry.j, entry.n) == (0, 1, 2) and entry.transform.shape == (4, 4)


@pytest.mark.parametrize("name", ["T.json", "T.JSON"])
def test_register_writes_transform_and_json(files, tmp_path, name):
    out = tmp_path / name
    proc = run("register", files / "src.ply", files / "ref.ply", "--weights", files / "tiny.safetensors", "-o", out,
               "--json")
    assert proc.returncode in (0, 1), proc.stderr  # random weights may fail their own checks, never crash
    result = json.loads(proc.stdout)
    T = np.array(result["transform"])
    assert T.shape == (4, 4) and np.all(np.isfinite(T))
    saved = json.loads(out.read_text())
    assert saved["transform"] == result["transform"] and saved["confidence"] == result["confidence"]


@pytest.mark.parametrize("case,needle", [
    ("missing.ply", "no such file"),
    ("empty.ply", "empty.ply"),
    ("two.xyz", "points"),
    ("nan.xyz", "NaN"),
    ("garbage.ply", "garbage.ply"),
    ("dir", "directory"),
    ("cloud.foo", "cloud.foo"),
    ("truncated.bin", "truncated"),
    ("inf.npy", "Inf"),
])
def test_register_bad_inputs(files, case, needle):
    path = files if case == "dir" else files / case
    proc = run("register", path, files / "ref.ply", "--weights", files / "tiny.safetensors")
    assert_one_line_error(proc, needle)


def test_register_wrong_weights(files):
    assert_one_line_error(run("register", files / "src.ply", files / "ref.ply", "--weights", files / "wrong.pth.tar"),
                          "wrong.pth.tar")


def test_register_weights_for_another_architecture(files):
    proc = run("register", files / "src.ply", files / "ref.ply", "--weights", files / "tiny.safetensors",
               "--config", "3dmatch")
    assert_one_line_error(proc, "does not match the model")


def test_unknown_preset(files):
    proc = run("register", files / "src.ply", files / "ref.ply", "--weights", files / "tiny.safetensors",
               "--config", "nosuchpreset")
    assert_one_line_error(proc, "unknown preset")


def test_millimetre_input_gets_scale_advice(files, tmp_path):
    src, ref, _ = room_pair(0)
    write_points(tmp_path / "mm.ply", ref * 1000)
    proc = run("register", tmp_path / "mm.ply", files / "ref.ply", "--weights", files / "tiny.safetensors")
    assert_one_line_error(proc, "--scale")


def test_inspect_writes_ply_and_picture(files, tmp_path):
    proc = run("inspect", files / "ref.ply", "-o", tmp_path / "nodes.ply", "--picture", tmp_path / "nodes.png",
               "--json", check_code=0)
    info = json.loads(proc.stdout)
    assert info["nodes"] == info["salient"] + info["nonsalient"] > 0
    assert (tmp_path / "nodes.png").stat().st_size > 1000
    from hybridpoint.data.io import read_points

    assert len(read_points(tmp_path / "nodes.ply")) == info["nodes"]


def test_register_many_resumes(files, tmp_path):
    csv = tmp_path / "pairs.csv"
    csv.write_text(f"ref,src\n{files / 'ref.ply'},{files / 'src.ply'}\n{files / 'ref.ply'},{tmp_path / 'late.ply'}\n")
    out = tmp_path / "res.jsonl"
    proc = run("register-many", csv, "-o", out, "--weights", files / "tiny.safetensors", check_code=3)
    lines = out.read_text().splitlines()
    assert len(lines) == 2 and "error" in json.loads(lines[1])
    assert "1 errors" in proc.stderr
    assert "\r" not in proc.stderr and "pairs:" not in proc.stderr  # no progress bar when stderr is not a terminal
    (tmp_path / "late.ply").write_bytes((files / "src.ply").read_bytes())  # the user fixes the missing file
    proc = run("register-many", csv, "-o", out, "--weights", files / "tiny.safetensors", "--log", tmp_path / "all.log")
    assert proc.returncode in (0, 1), proc.stderr  # random weights may fail their checks (1), never error (3)
    lines = out.read_text().splitlines()
    assert len(lines) == 2 and all("error" not in json.loads(line) for line in lines)  # retried, not duplicated
    assert "1 retried, 1 already done" in proc.stderr
    from hybridpoint.evaluation.logs import read_log

    first, second = read_log(tmp_path / "all.log")  # ids renumbered (no cloud_bin_N names): ref 0, src 1, late 2
    assert (first.i, first.j, first.n, second.i, second.j) == (0, 1, 3, 0, 2)
    assert "renumbered" in proc.stderr
    np.testing.assert_allclose(first.transform, json.loads(lines[0])["transform"], atol=1e-7)


def test_visualize_with_transform(files, tmp_path):
    png = tmp_path / "a.png"
    run("visualize", files / "src.ply", files / "ref.ply", "-t", files / "T.txt", "-o", png, check_code=0)
    assert png.stat().st_size > 1000


def test_visualize_needs_an_output(files):
    assert_one_line_error(run("visualize", files / "src.ply", files / "ref.ply", "-t", files / "T.txt"), "nothing to do")


def test_register_unknown_refine_is_one_line(files):
    proc = run("register", files / "src.ply", files / "ref.ply", "--weights", files / "tiny.safetensors",
               "--refine", "ndt")
    assert_one_line_error(proc, "--refine", "ndt")


@pytest.mark.parametrize("option,value,needle", [
    ("-o", "nodir/T.txt", "does not exist"),
    ("-o", "T.xyz", ".txt, .npy, .json, .log"),
    ("-o", ".", "is a directory"),
    ("--picture", "nodir/p.png", "does not exist"),
    ("--picture", "p.jpg", ".png"),
    ("--device", "cuda:7", "cuda:7"),
    ("--device", "tpu", "device"),
])
def test_register_checks_outputs_before_the_work(files, tmp_path, option, value, needle):
    import torch

    if value == "cuda:7" and torch.cuda.device_count() > 7:
        pytest.skip("this machine has a cuda:7")
    proc = subprocess.run([sys.executable, "-m", "hybridpoint.cli", "register", files / "src.ply", files / "ref.ply",
                           "--weights", files / "tiny.safetensors", option, value], capture_output=True, text=True,
                          timeout=300, cwd=tmp_path)
    assert_one_line_error(proc, needle)
    assert "correspondences" not in proc.stderr  # refused before registering
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # no folder made, no file written


def _visualize_without(module, files, tmp_path, *options):
    """``visualize`` in a subprocess where importing ``module`` fails (a stand-in package first on the path)."""
    fake = tmp_path / "fake" / module
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text(f"raise ImportError('No module named {module}')\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(fake.parent), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, "-m", "hybridpoint.cli", "visualize", files / "src.ply", files / "ref.ply",
                           "--weights", files / "tiny.safetensors", *options],
                          capture_output=True, text=True, timeout=300, env=env)


def test_visualize_html_needs_plotly_before_the_work(files, tmp_path):
    proc = _visualize_without("plotly", files, tmp_path, "--html", tmp_path / "v.html")
    assert_one_line_error(proc, "plotly")
    assert not (tmp_path / "v.html").exists()
    assert_one_line_error(run("visualize", files / "src.ply", files / "ref.ply", "-t", files / "T.txt", "-o",
                              tmp_path / "a.jpg"), ".png")


def test_visualize_show_needs_open3d_before_the_work(files, tmp_path):
    proc = _visualize_without("open3d", files, tmp_path, "--show", "-o", tmp_path / "v.png")
    assert_one_line_error(proc, "Open3D")
    assert "correspondences" not in proc.stderr and not (tmp_path / "v.png").exists()  # refused before registering


@pytest.mark.parametrize("command", ["register", "inspect"])
def test_a_shipped_model_name_excludes_weights_and_config(files, command):
    pair = (files / "src.ply", files / "ref.ply") if command == "register" else (files / "ref.ply",)
    assert_one_line_error(run(command, *pair, "--model", "indoor", "--config", "kitti"), "--model", "--config")
    assert_one_line_error(run(command, *pair, "--model", "outdoor", "--weights", files / "tiny.safetensors"),
                          "--model", "--weights")


def test_inspect_chooses_the_model_like_register(files, tmp_path):
    indoor = json.loads(run("inspect", files / "ref.ply", "--json", check_code=0).stdout)
    street = REPO / "samples" / "street_ref.ply"  # a LiDAR scan: register picks the outdoor model
    auto = json.loads(run("inspect", street, "--json", check_code=0).stdout)
    for args in (("--model", "outdoor"), ("--config", "outdoor"), ("--config", "kitti")):
        named = json.loads(run("inspect", street, *args, "--json", check_code=0).stdout)
        assert named["voxel_size"] >= 0.1, args
    assert indoor["voxel_size"] < 0.1 <= auto["voxel_size"]
    assert_one_line_error(run("inspect", street, "--model", "attic"), "unknown model")
    assert_one_line_error(run("inspect", street, "-o", tmp_path / "nodes.foo"), ".ply")


@pytest.fixture(scope="module")
def train_files(files, tmp_path_factory):
    from tests.helpers import tiny_config

    d = tmp_path_factory.mktemp("train")
    (d / "tiny.json").write_text(tiny_config().to_json())
    (d / "pairs.csv").write_text(f"ref,src,transform\n{files / 'ref.ply'},{files / 'src.ply'},{files / 'T.txt'}\n")
    return d


def _old_run(folder):
    (folder / "last").mkdir(parents=True)
    (folder / "history.jsonl").write_text("".join(json.dumps({"type": "train", "step": i}) + "\n" for i in range(11)))


def test_train_refuses_to_clobber_a_run(train_files, tmp_path):
    run_dir = tmp_path / "run"
    _old_run(run_dir)
    base = ("train", "-d", "csv", "--root", train_files / "pairs.csv", "-c", train_files / "tiny.json", "-o", run_dir,
            "--workers", "0", "--max-steps", "1")
    assert_one_line_error(run(*base), "--resume", "--overwrite")
    assert len((run_dir / "history.jsonl").read_text().splitlines()) == 11  # untouched
    assert_one_line_error(run(*base, "--resume", "--overwrite"), "exclude")
    assert_one_line_error(run(*base[:-6], "-o", tmp_path / "fresh", "--resume"), "no checkpoint to resume")
    proc = run(*base[:-1], "0", "--overwrite", check_code=0)  # 0 steps: the refusal and the clean start, not training
    assert not (run_dir / "history.jsonl").exists() or not (run_dir / "history.jsonl").read_text().strip()
    assert not (run_dir / "last").exists()  # the old run's checkpoint is gone (a later --resume cannot mix runs)
    assert proc.stderr.strip().splitlines()[-1] == "trained to step 0, no finite loss; no checkpoint written"


def test_train_init_threads_and_their_errors(files, train_files, tmp_path):
    """--init starts from given weights (one Adam step later the weights are still those, not a fresh draw);
    --init with --resume, a missing --init file and a reversed --pair-distance are one-line errors."""
    from hybridpoint.model.checkpoint import read_state_dict

    init = tiny_checkpoint(tmp_path / "init.safetensors", seed=5)
    base = ("train", "-d", "csv", "--root", train_files / "pairs.csv", "-c", train_files / "tiny.json",
            "--workers", "0", "--max-steps", "1")
    assert_one_line_error(run(*base, "-o", tmp_path / "a", "--init", tmp_path / "nope.safetensors"), "does not exist")
    assert_one_line_error(run(*base, "-o", tmp_path / "a", "--init", init, "--resume"), "--init", "--resume")
    assert_one_line_error(run(*base, "-o", tmp_path / "a", "--pair-distance", "12", "2"), "--pair-distance")
    run(*base, "-o", tmp_path / "run", "--init", init, "--threads", "1", check_code=0)
    trained = read_state_dict(tmp_path / "run" / "last" / "model.safetensors")[0]
    start = read_state_dict(init)[0]
    fresh = read_state_dict(files / "tiny.safetensors")[0]  # the same config, another seed
    moved = max(float((trained[k] - start[k]).abs().max()) for k in start if start[k].is_floating_point())
    apart = max(float((fresh[k] - start[k]).abs().max()) for k in start if start[k].is_floating_point())
    assert moved < 0.01 < apart, (moved, apart)
