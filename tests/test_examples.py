"""examples/register_sequence.py: pose chaining (known transforms), the whole script with a scripted
``register`` (in process), and as a user runs it (subprocess, tiny random-weight model, error path)."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial import cKDTree

import hybridpoint
from hybridpoint.data.io import read_points, write_points
from hybridpoint.evaluation.logs import read_log
from tests.helpers import room_cloud, tiny_checkpoint

SCRIPT = Path(__file__).resolve().parents[1] / "examples" / "register_sequence.py"
VOXEL = 0.1
# The .log stores %15.8e (9 significant digits) and the .txt %.10f: entries of size <= ~5 round-trip to ~5e-8.
LOG_TOL = 1e-7


def pose(k: int) -> np.ndarray:
    """World pose of scan k (scan -> world): 20 degrees of yaw and ~0.5 m per step, so a wrong chain is visible."""
    a = np.deg2rad(20.0 * k + 5.0)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    T[:3, 3] = [0.4 * k, -0.3 * k, 0.1 * k]
    return T


@pytest.fixture(scope="module")
def script():
    spec = importlib.util.spec_from_file_location("register_sequence", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    """Three overlapping 2 m windows of one room (5 cm spacing keeps them ~8k points), each in its own frame."""
    d = tmp_path_factory.mktemp("sequence")
    room = room_cloud(0, spacing=0.05)
    paths, clouds = [], []
    for k, lo in enumerate((0.0, 0.5, 1.0)):
        world = room[(room[:, 0] >= lo) & (room[:, 0] <= lo + 2.0)]
        clouds.append(hybridpoint.apply_transform(world, hybridpoint.invert_transform(pose(k))))
        paths.append(d / f"scan{k}.ply")
        write_points(paths[-1], clouds[-1])
    return SimpleNamespace(dir=d, paths=paths, clouds=clouds)


def assert_map_matches(map_points: np.ndarray, clouds: list[np.ndarray], poses: list[np.ndarray]) -> None:
    """The map is the posed scans grid-subsampled: a barycentre lies in a cell holding at least one of its points,
    and every point's cell has a barycentre, so both directions are within one cell diagonal (voxel * sqrt 3)."""
    posed = np.concatenate([hybridpoint.apply_transform(c, T) for c, T in zip(clouds, poses)])
    reach = VOXEL * np.sqrt(3) + 1e-6
    assert 0 < len(map_points) < len(posed)
    assert cKDTree(posed).query(map_points)[0].max() <= reach
    assert cKDTree(map_points).query(posed)[0].max() <= reach


def test_chain_poses_composes_known_motions(script):
    world = [pose(k) for k in range(4)]
    relative = [np.linalg.inv(world[k - 1]) @ world[k] for k in range(1, 4)]  # T_{k-1,k}: scan k into k-1
    poses = script.chain_poses(relative)
    assert len(poses) == 4
    np.testing.assert_array_equal(poses[0], np.eye(4))
    for k in range(4):  # pose_k maps scan k into scan 0 = inv(P_0) @ P_k; 1e-12: float64 products of 4 matrices
        np.testing.assert_allclose(poses[k], np.linalg.inv(world[0]) @ world[k], atol=1e-12)
    # Hand-computed: two pure translations add, a translation after a 90 degree yaw is rotated.
    shift = np.eye(4)
    shift[:3, 3] = [1.0, 0, 0]
    yaw = np.array([[0.0, -1, 0, 0], [1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    np.testing.assert_array_equal(script.chain_poses([shift, shift])[2][:3, 3], [2.0, 0, 0])
    np.testing.assert_array_equal(script.chain_poses([yaw, shift])[2][:3, 3], [0.0, 1, 0])
    np.testing.assert_array_equal(script.chain_poses([])[0], np.eye(4))


def test_script_chains_and_keeps_identity_on_failure(script, scans, monkeypatch, capsys, caplog, tmp_path):
    """A scripted register: pair (0, 1) succeeds with the true motion, pair (1, 2) fails → scan 2 keeps pose 1."""

    def fake_register(src, ref, model):
        k = next(i for i, c in enumerate(scans.clouds) if np.array_equal(c, src))
        assert np.array_equal(ref, scans.clouds[k - 1]), "each scan must be registered onto the previous one"
        T = np.linalg.inv(pose(k - 1)) @ pose(k)
        return SimpleNamespace(transform=T, success=k == 1, fitness=0.9, message="" if k == 1 else "no matches")

    monkeypatch.setattr(hybridpoint, "load_model", lambda **kw: "model")
    monkeypatch.setattr(hybridpoint, "register", fake_register)
    out = tmp_path / "map.ply"
    logs = [tmp_path / "poses.log", tmp_path / "poses.txt"]
    code = script.main([*map(str, scans.paths), "-w", "unused", "--voxel", str(VOXEL), "-o", str(out),
                        "--poses", str(logs[0]), "--poses", str(logs[1])])
    assert code == 0
    expected = [np.eye(4), np.linalg.inv(pose(0)) @ pose(1)]
    expected.append(expected[1])
    entries = read_log(logs[0])
    assert [(e.i, e.j, e.n) for e in entries] == [(0, 0, 3), (0, 1, 3), (0, 2, 3)]
    np.testing.assert_allclose([e.transform for e in entries], expected, atol=LOG_TOL)
    np.testing.assert_allclose(np.loadtxt(logs[1]).reshape(-1, 4, 4), expected, atol=LOG_TOL)
    assert_map_matches(read_points(out), scans.clouds, expected)
    assert "scan 2 onto 1: registration failed (no matches); keeping the identity relative motion" in caplog.text
    lines = capsys.readouterr().out.splitlines()
    assert [ln.split("\t")[2] for ln in lines] == ["ok", "ok", "failed (identity)"]


def test_script_end_to_end_with_a_tiny_model(scans):
    """Random weights: the poses are not accurate, only well-formed, chained and consistent with the map."""
    d = scans.dir
    weights = tiny_checkpoint(d / "tiny.safetensors")
    out, log, txt = d / "map.ply", d / "poses.log", d / "poses.txt"
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), *map(str, scans.paths), "--weights", str(weights), "--device", "cpu",
         "--voxel", str(VOXEL), "--min-fitness", "0", "-o", str(out), "--poses", str(log), "--poses", str(txt)],
        capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    assert len(proc.stdout.splitlines()) == 3, proc.stdout
    entries = read_log(log)
    assert [(e.i, e.j, e.n) for e in entries] == [(0, 0, 3), (0, 1, 3), (0, 2, 3)]
    poses = np.array([e.transform for e in entries])
    np.testing.assert_allclose(poses[0], np.eye(4), atol=LOG_TOL)
    R = poses[:, :3, :3]
    np.testing.assert_allclose(R.transpose(0, 2, 1) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-6)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-6)
    np.testing.assert_array_equal(poses[:, 3], np.broadcast_to([0.0, 0, 0, 1], (3, 4)))
    np.testing.assert_allclose(np.loadtxt(txt).reshape(-1, 4, 4), poses, atol=LOG_TOL)
    assert_map_matches(read_points(out), scans.clouds, list(poses))


def test_missing_scan_is_a_one_line_error(scans, tmp_path):
    missing = tmp_path / "missing.ply"
    proc = subprocess.run([sys.executable, str(SCRIPT), str(scans.paths[0]), str(missing), "-w", "unused.safetensors",
                           "-o", str(tmp_path / "map.ply")], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [f"register_sequence.py: error: {missing}: no such file"]
    assert not (tmp_path / "map.ply").exists()


def test_bad_poses_extension_is_rejected_before_any_work(script, scans, capsys):
    with pytest.raises(SystemExit) as exc:
        script.main([str(scans.paths[0]), "-w", "unused", "--poses", "poses.json"])
    assert exc.value.code == 2
    assert "--poses poses.json: unknown extension (use .log or .txt)" in capsys.readouterr().err
