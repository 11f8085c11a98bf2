"""Synthetic pairs that cannot be registered: the negatives a success flag is calibrated against.

:func:`negative_pairs` cycles through the cases of a ``kind``; pair ``i`` of seed ``s`` (:func:`negative_pair`) is
drawn from the seed sequence ``(s, i)``, so every pair is bitwise reproducible on its own.

Indoor (3DMatch-like: ~2.5 cm spacing, a few mm of noise, 10-25k points except the lines):

* ``planes``: two noisy rectangles of different sizes (a plane leaves 3 degrees of freedom free);
* ``lines``: two thin noisy rods of different lengths (a rod leaves 2: slide and spin);
* ``spheres``: two independently sampled spheres (rotation unobservable);
* ``halves``: one rendered room fragment cut by a vertical plane, 0.3 m of it removed at the cut, the second
  half put in a random frame: the halves share no surface (``transform`` gives their true placement);
* ``room-vs-box``: a room fragment against the surface of a random box;
* ``unrelated-rooms``: fragments of two different apartments.

Outdoor (KITTI-like 64-beam scans on the 0.3 m grid, gravity-aligned, the src in a random yaw frame):

* ``ground``: two scans of an empty flat ground (planar);
* ``corridor``: ground between two parallel walls far longer than the range (slides along the walls);
* ``halves``: the front (x > 1.5 m) and the back (x < -1.5 m) of one street scan;
* ``unrelated-streets``: scans of two different streets.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from ...errors import ConfigError
from ...geometry import apply_transform, make_pose
from .indoor import IndoorConfig, render_apartment_fragment
from .outdoor import OutdoorConfig, make_street, render_scan, scan_pose, voxelize_scan
from .scenes import SceneBuilder, rot_z

INDOOR_CASES = ("planes", "lines", "spheres", "halves", "room-vs-box", "unrelated-rooms")
OUTDOOR_CASES = ("ground", "corridor", "halves", "unrelated-streets")
SPACING = 0.025  # metres: the 3DMatch grid
NOISE = 0.003  # metres: surface noise of the analytic indoor shapes
HALF_GAP = 0.15  # metres removed on each side of the cut: the indoor halves are >= 0.3 m apart
OUTDOOR_HALF_GAP = 1.5  # metres: the outdoor halves are >= 3 m apart

Pair = dict[str, Any]


def negative_pairs(kind: str, n: int, seed: int = 0,
                   config: IndoorConfig | OutdoorConfig | None = None) -> Iterator[Pair]:
    """``n`` negative pairs of ``kind`` (``"indoor"`` / ``"outdoor"``), the cases in turn: :func:`negative_pair`
    for indices ``0 .. n - 1``."""
    _check(kind, config)
    if int(n) < 0:
        raise ConfigError(f"n must be >= 0, got {n}")
    for i in range(int(n)):
        yield negative_pair(kind, i, seed, config)


def negative_pair(kind: str, index: int, seed: int = 0, config: IndoorConfig | OutdoorConfig | None = None) -> Pair:
    """Negative pair ``index`` of ``kind``: case ``cases[index % len(cases)]``, drawn from ``(seed, index)``.

    Returns a dict: ``name`` (``"<case>-<index>"``), ``case``, ``index``, ``ref_points`` / ``src_points``
    (N, 3) float64 and ``transform``: (4, 4) src -> ref true placement for the halves (under which they do not
    overlap), None where the two clouds have no relation. ``config`` shrinks the rendered cases (tests).
    """
    _check(kind, config)
    if int(index) < 0:
        raise ConfigError(f"index must be >= 0, got {index}")
    names = INDOOR_CASES if kind == "indoor" else OUTDOOR_CASES
    cfg = config or (IndoorConfig() if kind == "indoor" else OutdoorConfig())
    i = int(index)
    case = names[i % len(names)]
    ref, src, transform = _CASES[kind][case](np.random.default_rng((int(seed), i)), cfg)
    return {"name": f"{case}-{i:03d}", "case": case, "index": i, "ref_points": np.asarray(ref, np.float64),
            "src_points": np.asarray(src, np.float64), "transform": transform}


def _check(kind: str, config: Any) -> None:
    if kind not in _CASES:
        raise ConfigError(f"unknown negative kind '{kind}' (expected 'indoor' or 'outdoor')")
    expected = IndoorConfig if kind == "indoor" else OutdoorConfig
    if config is not None and not isinstance(config, expected):
        raise ConfigError(f"{kind} negatives need a {expected.__name__}, got {type(config).__name__}")


# ------------------------------------------------------------------------------------ analytic shapes


def _random_pose(rng: np.random.Generator, shift: float = 1.0) -> np.ndarray:
    """(4, 4) random rotation and a translation within ``shift`` metres per axis."""
    return make_pose(Rotation.random(random_state=rng).as_matrix(), rng.uniform(-shift, shift, 3))


def _plane(rng: np.random.Generator, area: float) -> np.ndarray:
    """(N, 3) a rectangle of ``area`` m² (aspect 1-2) on the 2.5 cm grid, jittered, with normal noise."""
    aspect = rng.uniform(1.0, 2.0)
    a, b = np.sqrt(area * aspect), np.sqrt(area / aspect)
    u, v = np.meshgrid(np.arange(0.0, a, SPACING), np.arange(0.0, b, SPACING), indexing="ij")
    pts = np.stack([u.ravel() - a / 2, v.ravel() - b / 2, np.zeros(u.size)], 1)
    pts[:, :2] += rng.uniform(-0.3, 0.3, (len(pts), 2)) * SPACING
    pts[:, 2] += rng.normal(0.0, NOISE, len(pts))
    return apply_transform(pts, _random_pose(rng))


def _rod(rng: np.random.Generator, length: float, radius: float = 0.01) -> np.ndarray:
    """(N, 3) a thin noisy rod: 8 points per 2.5 cm step on a ``radius`` tube along a random direction."""
    steps = np.repeat(np.arange(0.0, length, SPACING), 8)
    t = steps + rng.uniform(0.0, SPACING, len(steps))
    ang = rng.uniform(0, 2 * np.pi, len(t))
    pts = np.stack([t - length / 2, radius * np.cos(ang), radius * np.sin(ang)], 1) + rng.normal(0, NOISE, (len(t), 3))
    return apply_transform(pts, _random_pose(rng))


def _sphere(rng: np.random.Generator, radius: float) -> np.ndarray:
    """(N, 3) a Fibonacci-sampled sphere at ~2.5 cm spacing, radial noise, random centre."""
    n = int(4 * np.pi * radius**2 / SPACING**2)
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = np.pi * (1 + 5**0.5) * k + rng.uniform(0, 2 * np.pi)
    r = np.sqrt(1 - z**2)
    dirs = np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)
    pts = dirs * (radius + rng.normal(0.0, NOISE, n))[:, None]
    return apply_transform(pts, _random_pose(rng))


def _box_surface(rng: np.random.Generator) -> np.ndarray:
    """(N, 3) the six faces of a random box (sides 1-1.8 m) on a 2.5 cm grid, with noise, random pose."""
    size = rng.uniform(1.0, 1.8, 3)
    faces = []
    for axis in range(3):
        i, j = [a for a in range(3) if a != axis]
        u, v = np.meshgrid(np.arange(0.0, size[i], SPACING), np.arange(0.0, size[j], SPACING), indexing="ij")
        for side in (0.0, size[axis]):
            f = np.zeros((u.size, 3))
            f[:, i], f[:, j], f[:, axis] = u.ravel(), v.ravel(), side + rng.normal(0, NOISE, u.size)
            faces.append(f)
    return apply_transform(np.concatenate(faces) - size / 2, _random_pose(rng))


# -------------------------------------------------------------------------------------- indoor scenes


def _room_fragment(rng: np.random.Generator, cfg: IndoorConfig) -> np.ndarray:
    """(N, 3) one rendered 3DMatch-like fragment of a fresh apartment, in its first camera's frame."""
    for _ in range(cfg.max_attempts):
        frag = render_apartment_fragment(rng, cfg)[2]
        if frag is not None:
            return frag
    raise ConfigError(f"no indoor fragment within point_range {cfg.point_range} after {cfg.max_attempts} scenes")


def _split(points: np.ndarray, axis: np.ndarray, gap: float) -> tuple[np.ndarray, np.ndarray]:
    """The points more than ``gap`` below / above the median along unit ``axis`` (so >= 2 gap apart)."""
    proj = points @ axis
    mid = np.median(proj)
    return points[proj < mid - gap], points[proj > mid + gap]


def _indoor_halves(rng, cfg):
    frag = _room_fragment(rng, cfg)
    centred = frag[:, [0, 2]] - frag[:, [0, 2]].mean(0)  # camera x / z: horizontal for a level camera
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    axis = np.array([vt[0, 0], 0.0, vt[0, 1]])  # the fragment's long horizontal direction
    ref, src_true = _split(frag, axis, HALF_GAP)
    place = _random_pose(rng)  # src frame -> ref frame
    return ref, apply_transform(src_true, np.linalg.inv(place)), place


def _planes(rng, cfg):
    return _plane(rng, rng.uniform(6.5, 10.0)), _plane(rng, rng.uniform(11.0, 15.0)), None


def _lines(rng, cfg):
    return _rod(rng, rng.uniform(2.0, 3.5)), _rod(rng, rng.uniform(4.0, 6.0)), None


def _spheres(rng, cfg):
    return _sphere(rng, rng.uniform(0.7, 1.1)), _sphere(rng, rng.uniform(0.7, 1.1)), None


def _room_vs_box(rng, cfg):
    return _room_fragment(rng, cfg), _box_surface(rng), None


def _unrelated_rooms(rng, cfg):
    return _room_fragment(rng, cfg), _room_fragment(rng, cfg), None


# ------------------------------------------------------------------------------------- outdoor scenes


def _scan(scene, rng, cfg: OutdoorConfig, x: float = 0.0, y: float = 0.0) -> np.ndarray:
    """(N, 3) a voxelised LiDAR scan from (x, y) with a random heading and a small tilt, in the sensor frame."""
    tilt = np.radians(cfg.tilt_deg)
    pose = scan_pose(x, y, rng.uniform(-np.pi, np.pi), *rng.uniform(-tilt, tilt, 2), cfg.sensor_height)
    return voxelize_scan(render_scan(scene, pose, cfg, rng), cfg)


def _ground_scene():
    return SceneBuilder().add_rect((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), (1.0, 0.0, 0.0), np.inf, np.inf)


def _ground(rng, cfg):
    scene = _ground_scene().build()
    return _scan(scene, rng, cfg), _scan(scene, rng, cfg, *rng.uniform(-5.0, 5.0, 2)), None


def _corridor(rng, cfg):
    b = _ground_scene()
    half, height = rng.uniform(4.0, 8.0), rng.uniform(3.0, 8.0)
    for side in (-1.0, 1.0):  # walls 1 km long: no end within the 80 m range
        b.add_box((0.0, side * (half + 0.25), height / 2), (1000.0, 0.5, height))
    scene = b.build()
    y = rng.uniform(-0.5, 0.5, 2) * half
    return _scan(scene, rng, cfg, 0.0, y[0]), _scan(scene, rng, cfg, rng.uniform(3.0, 12.0), y[1]), None


def _outdoor_halves(rng, cfg):
    scene, street = make_street(rng, cfg)
    scan = _scan(scene, rng, cfg, 0.0, street.lane_y)
    ref, src_true = _split(scan, np.array([1.0, 0.0, 0.0]), OUTDOOR_HALF_GAP)
    place = make_pose(rot_z(rng.uniform(-np.pi, np.pi)), [*rng.uniform(-10.0, 10.0, 2), 0.0])
    return ref, apply_transform(src_true, np.linalg.inv(place)), place


def _unrelated_streets(rng, cfg):
    scans = []
    for _ in range(2):
        scene, street = make_street(rng, cfg)
        scans.append(_scan(scene, rng, cfg, 0.0, street.lane_y))
    return scans[0], scans[1], None


_CASES = {
    "indoor": {"planes": _planes, "lines": _lines, "spheres": _spheres, "halves": _indoor_halves,
               "room-vs-box": _room_vs_box, "unrelated-rooms": _unrelated_rooms},
    "outdoor": {"ground": _ground, "corridor": _corridor, "halves": _outdoor_halves,
                "unrelated-streets": _unrelated_streets},
}
