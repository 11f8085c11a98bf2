"""Small synthetic data and models for tests (no shared data needed)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from hybridpoint.config import get_config


def tiny_config(name: str = "3dmatch"):
    """The full architecture at widths / 8 (fast on CPU), with fixed neighbour limits."""
    return get_config(
        name,
        backbone={"init_dim": 8, "output_dim": 32, "group_norm": 4},
        transformer={"input_dim": 128, "hidden_dim": 32, "output_dim": 32},
        pyramid={"neighbor_limits": [38, 36, 36, 38]},
    )


def room_cloud(seed: int = 0, spacing: float = 0.025) -> np.ndarray:
    """Points on the inner surfaces of a 3 × 2.4 × 2.5 m room with two boxes inside, jittered (N, 3) float64."""
    rng = np.random.default_rng(seed)
    faces = []

    def plane(origin, u, v, nu, nv):
        a, b = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
        pts = origin + a.reshape(-1, 1) * u * spacing + b.reshape(-1, 1) * v * spacing
        faces.append(pts)

    ex, ey, ez = np.eye(3)
    sx, sy, sz = 3.0, 2.4, 2.5
    n = lambda length: int(length / spacing)  # noqa: E731
    plane(np.zeros(3), ex, ey, n(sx), n(sy))  # floor
    plane(np.zeros(3), ex, ez, n(sx), n(sz))  # walls
    plane(np.zeros(3), ey, ez, n(sy), n(sz))
    plane(np.array([sx, 0, 0]), ey, ez, n(sy), n(sz))
    for corner, size in (((0.5, 0.6, 0.0), (0.8, 0.5, 0.7)), ((1.9, 1.4, 0.0), (0.5, 0.6, 1.1))):
        c, s = np.array(corner), np.array(size)
        plane(c + [0, 0, s[2]], ex, ey, n(s[0]), n(s[1]))
        plane(c, ex, ez, n(s[0]), n(s[2]))
        plane(c, ey, ez, n(s[1]), n(s[2]))
        plane(c + [s[0], 0, 0], ey, ez, n(s[1]), n(s[2]))
        plane(c + [0, s[1], 0], ex, ez, n(s[0]), n(s[2]))
    pts = np.concatenate(faces)
    return pts + rng.normal(scale=0.002, size=pts.shape)


def random_transform(seed: int = 1, angle_deg: float = 20.0, shift: float = 0.3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    a = np.deg2rad(angle_deg)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k
    T[:3, 3] = rng.normal(size=3) * shift
    return T


def room_pair(seed: int = 0):
    """(src, ref, T_ref_src): ref is the room, src the same room seen in a moved frame."""
    ref = room_cloud(seed)
    T = random_transform(seed + 1)
    src = (ref - T[:3, 3]) @ T[:3, :3]  # src = T^-1 ref
    return src, ref, T


def write_room_pair(directory: Path, seed: int = 0):
    """``room_pair(seed)`` written as ``directory/src.ply`` and ``directory/ref.ply``; returns (src, ref, T_ref_src)."""
    from hybridpoint.data.io import write_points

    src, ref, T = room_pair(seed)
    write_points(directory / "src.ply", src)
    write_points(directory / "ref.ply", ref)
    return src, ref, T


def tiny_checkpoint(path: Path, seed: int = 0) -> Path:
    from hybridpoint.model.checkpoint import create_model, save_checkpoint

    return save_checkpoint(create_model(tiny_config(), seed=seed), path)


# ------------------------------------------------------------------------------------------------- CLI


def run(*args, check_code=None):
    """``python -m hybridpoint.cli ARGS`` as a user runs it (optionally asserting its exit code)."""
    proc = subprocess.run([sys.executable, "-m", "hybridpoint.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=900)  # one tiny registration took 3 min on a loaded 2-core machine
    if check_code is not None:
        assert proc.returncode == check_code, (proc.returncode, proc.stdout, proc.stderr)
    return proc


def assert_one_line_error(proc, *needles):
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.startswith("hybridpoint: error")]
    assert len(lines) == 1, proc.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]


def estimate_at(degrees: float, points: np.ndarray):
    """A scripted search pass: the ``search.Estimate`` of a turn by ``degrees`` about z (about the points'
    centroid), with the turned points as its correspondences."""
    from scipy.spatial.transform import Rotation

    from hybridpoint.registration.rotation_search import rotation_about
    from hybridpoint.search import Estimate

    T = rotation_about(Rotation.from_euler("z", degrees, degrees=True).as_matrix(), points.mean(axis=0))
    return Estimate(T, points @ T[:3, :3].T + T[:3, 3], points, np.ones(len(points)), None, "")
