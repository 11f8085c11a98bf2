"""3DMatch-like synthetic pairs: procedural apartments seen by a simulated RGB-D camera.

Pipeline of :func:`make_indoor_pair`:

1. an apartment of 1-3 connected rooms (3-8 m sides, 2.5-3 m high; 10 cm walls cut around doors and
   windows), furniture built from boxes/cylinders/ellipsoids, clutter on tables, shelves and floors, flat
   wall decorations;
2. fragment A: a short hand-held trajectory (``num_frames`` poses over 0.4-1.0 m, slow pan, looking
   slightly down at something 1-3 m away) rendered by a 640x480, fx = fy = 585 camera at every
   ``subsample``-th pixel (one random sub-pixel offset per frame); Kinect-like depth noise
   ``sigma(z) = noise_scale * (0.0012 + 0.0019 (z - 0.4)^2)``; random, depth-edge and dark-material
   dropout; 0.3-4 m depth range. Frames are fused in the first camera's frame, then put on the 3DMatch
   grid: the first point of each ``floor(p / 0.025)`` cell, as in the Predator release (or the
   barycentre, ``grid="barycentre"``). A fragment over ``point_range[1]`` points keeps only its leading
   frames (3DMatch fragments are frame chunks too); one under ``point_range[0]`` is redrawn;
3. fragment B: candidate trajectories near A's are scored by a cheap visibility estimate of the overlap
   (A's 10 cm subsample seen from B's key frames and vice versa, B from a clean low-resolution preview);
   the candidates closest to a target drawn in ``overlap_range`` are rendered until the exact overlap
   (:func:`~.scenes.overlap_ratio`: 3.75 cm, min of both sides) falls in ``overlap_range``
   (3DMatch: > 0.3, 3DLoMatch: 0.1-0.3);
4. ref = A, src = B, each in its own first-camera frame (OpenCV axes: x right, y down, z forward; the
   world poses are random), with the exact ``ref = R @ src + t``: ``inv(pose_A) @ pose_B``.

``noise_scale = 1`` (the raw Kinect model) is the default because it matches the real test fragments
best: their median local plane residual (7.5 cm neighbourhoods) is 7-13 mm against 7-8 mm for ours, and
their neighbour density matches too; a TSDF-like thinner setting (0.35) gives ~2 mm (see
``benchmarks/bench_synthetic.py --compare``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ...config import get_config
from ...errors import ConfigError
from ...geometry import apply_transform, make_pose, relative_transform
from .scenes import (
    Scene,
    SceneBuilder,
    SyntheticPair,
    grid_barycentre,
    grid_first,
    overlap_ratio,
    raycast,
    rot_x,
    rot_y,
    rot_z,
    tile_order,
)

_ESTIMATE_BIAS = 0.04  # mean (exact - estimated) overlap over generated candidates
DARK = 2  # material tag: absorbs IR, mostly missing in depth images

# camera axes (x right, y down, z forward) expressed in a world frame looking along +x with z up
_CAM_BASE = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass
class IndoorConfig:
    """Camera, noise and fusion settings (defaults: 3DMatch-like; tests shrink them)."""

    width: int = 640
    height: int = 480
    fx: float = 585.0
    fy: float = 585.0
    cx: float = 320.0
    cy: float = 240.0
    subsample: int = 8  # render every n-th pixel in both directions
    num_frames: int = 30
    trajectory_length: tuple[float, float] = (0.4, 1.0)  # metres travelled by one fragment
    min_depth: float = 0.3
    max_depth: float = 4.0
    noise: bool = True
    noise_scale: float = 1.0
    dropout: float = 0.02  # random missing pixels
    edge_dropout: float = 0.5  # probability of dropping a pixel next to a depth discontinuity
    dark_dropout: float = 0.8  # probability of dropping a pixel on a dark-material primitive
    dark_fraction: float = 0.08  # fraction of furniture primitives made of dark material
    voxel_size: float = field(default_factory=lambda: get_config("3dmatch").pyramid.init_voxel_size)
    grid: str = "first"  # "first" (Predator release) or "barycentre"
    overlap_radius_factor: float = 1.5  # overlap radius = 1.5 voxels = 3.75 cm
    point_range: tuple[int, int] | None = (15000, 30000)  # fragments outside are redrawn; None: no check
    num_candidates: int = 6
    max_attempts: int = 6

    @property
    def overlap_radius(self) -> float:
        return self.overlap_radius_factor * self.voxel_size


# ------------------------------------------------------------------------------------------ apartment


@dataclass
class Layout:
    """Room rectangles (n, 4) ``x0, y0, x1, y1`` and height of a generated apartment."""

    rooms: np.ndarray
    height: float


def make_apartment(rng: np.random.Generator, config: IndoorConfig | None = None) -> tuple[Scene, Layout]:
    """A random apartment scene and its layout."""
    cfg = config or IndoorConfig()
    height = rng.uniform(2.5, 3.0)
    rooms = [np.array([0.0, 0.0, *rng.uniform(3.0, 8.0, 2)])]
    openings: list[tuple[int, float, float, float, float, float]] = []  # axis, coord, a, b, z0, z1
    for _ in range(int(rng.integers(0, 3))):
        for _try in range(10):
            parent = rooms[int(rng.integers(len(rooms)))]
            sx, sy = rng.uniform(3.0, 8.0, 2)
            if rng.random() < 0.5:  # attach on +x
                y0 = rng.uniform(parent[1] - sy + 1.3, parent[3] - 1.3)
                room = np.array([parent[2], y0, parent[2] + sx, y0 + sy])
                lo, hi, axis, coord = max(parent[1], y0), min(parent[3], y0 + sy), 1, parent[2]
            else:  # attach on +y
                x0 = rng.uniform(parent[0] - sx + 1.3, parent[2] - 1.3)
                room = np.array([x0, parent[3], x0 + sx, parent[3] + sy])
                lo, hi, axis, coord = max(parent[0], x0), min(parent[2], x0 + sx), 0, parent[3]
            if any(_overlap_area(room, r) > 1e-6 for r in rooms):
                continue
            w = rng.uniform(0.8, 1.0)
            a = rng.uniform(lo + 0.1, hi - 0.1 - w)
            openings.append((axis, coord, a, a + w, 0.0, rng.uniform(2.0, min(2.2, height - 0.2))))
            rooms.append(room)
            break
    rooms_arr = np.stack(rooms)
    openings += _windows(rng, rooms_arr, height, openings)
    b = SceneBuilder()
    for room in rooms_arr:
        _add_room_shell(b, room, height, openings)
    for room in rooms_arr:
        _furnish(b, rng, room, height, openings, cfg)
    return b.build(), Layout(rooms_arr, height)


def _overlap_area(a: np.ndarray, b: np.ndarray) -> float:
    return max(0.0, min(a[2], b[2]) - max(a[0], b[0])) * max(0.0, min(a[3], b[3]) - max(a[1], b[1]))


def _room_walls(room: np.ndarray) -> list[tuple[int, float, float, float, np.ndarray]]:
    """Walls as (axis along which the wall runs, fixed coordinate, from, to, inward normal (2,))."""
    x0, y0, x1, y1 = room
    return [
        (0, y0, x0, x1, np.array([0.0, 1.0])),
        (0, y1, x0, x1, np.array([0.0, -1.0])),
        (1, x0, y0, y1, np.array([1.0, 0.0])),
        (1, x1, y0, y1, np.array([-1.0, 0.0])),
    ]


def _windows(rng, rooms, height, doors) -> list[tuple[int, float, float, float, float, float]]:
    out = []
    for room in rooms:
        for axis, coord, a, b, normal in _room_walls(room):
            if rng.random() > 0.5 or b - a < 2.0:
                continue
            w = rng.uniform(0.8, min(2.0, b - a - 1.0))
            s = rng.uniform(a + 0.4, b - 0.4 - w)
            mid = np.zeros(2)
            mid[axis], mid[1 - axis] = s + 0.5 * w, coord
            outside = mid - 0.3 * normal
            if any(r[0] < outside[0] < r[2] and r[1] < outside[1] < r[3] for r in rooms):
                continue  # interior wall
            clash = any(o[0] == axis and abs(o[1] - coord) < 1e-9 and o[2] < s + w + 0.2 and s - 0.2 < o[3]
                        for o in doors + out)
            if not clash:
                out.append((axis, coord, s, s + w, rng.uniform(0.7, 1.0), rng.uniform(1.9, min(2.3, height - 0.15))))
    return out


def _add_room_shell(b: SceneBuilder, room: np.ndarray, height: float, openings) -> None:
    th = 0.1
    x0, y0, x1, y1 = room
    b.add_box_bounds((x0 - th / 2, y0 - th / 2, -th), (x1 + th / 2, y1 + th / 2, 0.0))
    b.add_box_bounds((x0 - th / 2, y0 - th / 2, height), (x1 + th / 2, y1 + th / 2, height + th))
    for axis, coord, a, e, _ in _room_walls(room):
        holes = sorted((o[2], o[3], o[4], o[5]) for o in openings if o[0] == axis and abs(o[1] - coord) < 1e-9)
        cuts = sorted({a - th / 2, e + th / 2, *[v for h in holes for v in h[:2] if a < v < e]})
        for s0, s1 in zip(cuts[:-1], cuts[1:]):
            mid = 0.5 * (s0 + s1)
            hole = next((h for h in holes if h[0] <= mid <= h[1]), None)
            spans = [(0.0, height)] if hole is None else [(0.0, hole[2]), (hole[3], height)]
            for z0, z1 in spans:
                if z1 - z0 < 1e-6:
                    continue
                lo, hi = np.zeros(3), np.zeros(3)
                lo[axis], hi[axis] = s0, s1
                lo[1 - axis], hi[1 - axis] = coord - th / 2, coord + th / 2
                lo[2], hi[2] = z0, z1
                b.add_box_bounds(lo, hi)


# ------------------------------------------------------------------------------------------ furniture
# Each maker builds an item in a local frame (x along its width, -y its back, z up from the floor) and
# returns (group, footprint (w, d), support surfaces [(cx, cy, half_x, half_y, z)]).


def _table(rng, cfg):
    g = SceneBuilder()
    w, d, h = rng.uniform(0.8, 1.8), rng.uniform(0.6, 1.0), rng.uniform(0.7, 0.78)
    g.add_box((0, 0, h - 0.02), (w, d, 0.04), tag=_tag(rng, cfg))
    r = rng.uniform(0.02, 0.035)
    for sx in (-1, 1):
        for sy in (-1, 1):
            g.add_cylinder(sx * (w / 2 - 0.06), sy * (d / 2 - 0.06), r, 0.0, h - 0.04)
    return g, (w, d), [(0.0, 0.0, w / 2 - 0.1, d / 2 - 0.1, h)]


def _chair(rng, cfg):
    g = SceneBuilder()
    s, h = rng.uniform(0.42, 0.5), rng.uniform(0.43, 0.48)
    tag = _tag(rng, cfg)
    g.add_box((0, 0, h), (s, s, 0.04), tag=tag)
    g.add_box((0, -s / 2 + 0.02, h + 0.25), (s, 0.04, rng.uniform(0.35, 0.5)), tag=tag)
    for sx in (-1, 1):
        for sy in (-1, 1):
            g.add_cylinder(sx * (s / 2 - 0.03), sy * (s / 2 - 0.03), 0.015, 0.0, h - 0.02)
    return g, (s, s), []


def _shelf(rng, cfg):
    g = SceneBuilder()
    w, d, h = rng.uniform(0.6, 1.6), rng.uniform(0.25, 0.4), rng.uniform(1.2, 2.1)
    tag = _tag(rng, cfg)
    for sx in (-1, 1):
        g.add_box((sx * (w / 2 - 0.01), 0, h / 2), (0.02, d, h), tag=tag)
    g.add_box((0, -d / 2 + 0.01, h / 2), (w, 0.02, h), tag=tag)
    levels = np.linspace(0.05, h - 0.02, int(rng.integers(3, 7)))
    for z in levels:
        g.add_box((0, 0, z), (w - 0.04, d, 0.02), tag=tag)
    return g, (w, d), [(0.0, 0.0, w / 2 - 0.08, d / 2 - 0.05, z + 0.01) for z in levels[:-1]]


def _bed(rng, cfg):
    g = SceneBuilder()
    w, length = rng.uniform(1.0, 1.8), rng.uniform(1.9, 2.1)
    hb = rng.uniform(0.3, 0.45)
    g.add_box((0, 0, hb / 2), (w, length, hb))
    g.add_box((0, 0.02, hb + 0.1), (w - 0.04, length - 0.06, 0.2))
    g.add_box((0, -length / 2 + 0.03, 0.5), (w, 0.06, 1.0), tag=_tag(rng, cfg))
    for sx in ([-w / 4, w / 4] if w > 1.4 else [0.0]):
        g.add_ellipsoid((sx, -length / 2 + 0.3, hb + 0.25), (0.3, 0.18, 0.08), rng.uniform(-0.2, 0.2))
    return g, (w, length), []


def _sofa(rng, cfg):
    g = SceneBuilder()
    w, d = rng.uniform(1.5, 2.4), rng.uniform(0.8, 0.95)
    tag = _tag(rng, cfg)
    g.add_box((0, 0.05, 0.21), (w - 0.3, d - 0.1, 0.42), tag=tag)
    g.add_box((0, -d / 2 + 0.1, 0.42), (w, 0.2, 0.84), tag=tag)
    for sx in (-1, 1):
        g.add_box((sx * (w / 2 - 0.08), 0.0, 0.3), (0.16, d, 0.6), tag=tag)
    for sx in np.linspace(-(w - 0.5) / 2, (w - 0.5) / 2, int(rng.integers(2, 4))):
        g.add_ellipsoid((sx, -d / 2 + 0.3, 0.6), (0.22, 0.08, 0.2), rng.uniform(-0.3, 0.3))
    return g, (w, d), [(0.0, 0.05, (w - 0.5) / 2, 0.2, 0.42)]


def _cabinet(rng, cfg):
    g = SceneBuilder()
    w, d, h = rng.uniform(0.4, 2.2), rng.uniform(0.35, 0.6), rng.uniform(0.5, 2.0)
    tag = _tag(rng, cfg)
    g.add_box((0, 0.01, 0.05), (w - 0.04, d - 0.06, 0.1))  # recessed plinth
    g.add_box((0, 0, 0.1 + (h - 0.1) / 2), (w, d, h - 0.1), tag=tag)
    n_doors = max(1, int(round(w / 0.5)))
    for x in np.linspace(-w / 2, w / 2, n_doors + 1)[1:-1]:  # door gaps as thin grooves
        g.add_box((x, d / 2, 0.1 + (h - 0.1) / 2), (0.008, 0.01, h - 0.14))
    if h < 1.3 and rng.random() < 0.4:  # wall cupboard above a counter
        g.add_box((0, -d / 2 + 0.18, h + 0.6 + 0.35), (w, 0.35, 0.7), tag=tag)
    return g, (w, d), [(0.0, 0.0, w / 2 - 0.05, d / 2 - 0.05, h)]


def _lamp(rng, cfg):
    g = SceneBuilder()
    h = rng.uniform(1.2, 1.8)
    g.add_cylinder(0, 0, 0.15, 0.0, 0.03)
    g.add_cylinder(0, 0, 0.015, 0.03, h)
    g.add_ellipsoid((0, 0, h + 0.1), (0.2, 0.2, 0.15))
    return g, (0.3, 0.3), []


_MAKERS = [_table, _chair, _shelf, _bed, _sofa, _cabinet, _lamp]
_WEIGHTS = np.array([3, 3, 2, 1, 1, 3, 1], float)
_AGAINST_WALL = {_shelf, _bed, _sofa, _cabinet}


def _tag(rng, cfg) -> int:
    return DARK if rng.random() < cfg.dark_fraction else 0


def _clutter(rng, g: SceneBuilder, cx, cy, hx, hy, z, n) -> None:
    """``n`` small objects on the support rectangle centred at (cx, cy) of half sizes (hx, hy) at height z."""
    for _ in range(n):
        x, y = cx + rng.uniform(-hx, hx), cy + rng.uniform(-hy, hy)
        kind = rng.random()
        if kind < 0.45:
            size = rng.uniform(0.04, 0.3, 3) * np.array([1.0, 1.0, 0.8])
            g.add_box((x, y, z + size[2] / 2), size, rng.uniform(0, np.pi))
        elif kind < 0.8:
            r, h = rng.uniform(0.025, 0.1), rng.uniform(0.06, 0.32)
            g.add_cylinder(x, y, r, z, z + h)
        else:
            radii = rng.uniform(0.04, 0.15, 3)
            g.add_ellipsoid((x, y, z + radii[2]), radii, rng.uniform(0, np.pi))


def _furnish(b: SceneBuilder, rng, room, height, openings, cfg) -> None:
    x0, y0, x1, y1 = room
    area = (x1 - x0) * (y1 - y0)
    taken: list[np.ndarray] = []  # axis-aligned footprints x0, y0, x1, y1 (with margin)
    for o in openings:  # keep doors clear
        if o[4] == 0.0:
            c = np.zeros(4)
            c[[o[0], o[0] + 2]] = o[2] - 0.1, o[3] + 0.1
            c[[1 - o[0], 3 - o[0]]] = o[1] - 0.9, o[1] + 0.9
            taken.append(c)
    n_items = int(rng.integers(4, 7 + int(area // 5)))
    for _ in range(n_items):
        maker = _MAKERS[int(rng.choice(len(_MAKERS), p=_WEIGHTS / _WEIGHTS.sum()))]
        g, (w, d), supports = maker(rng, cfg)
        for _try in range(8):
            if maker in _AGAINST_WALL:
                axis, coord, a, e, normal = _room_walls(room)[int(rng.integers(4))]
                if e - a < w + 0.2:
                    continue
                along = rng.uniform(a + w / 2 + 0.1, e - w / 2 - 0.1)
                pos = np.zeros(2)
                pos[axis], pos[1 - axis] = along, coord
                pos += normal * (0.05 + d / 2 + 0.01)
                yaw = np.arctan2(normal[1], normal[0]) - np.pi / 2 + rng.normal(0, 0.02)
            else:
                pos = np.array([rng.uniform(x0 + 0.4, x1 - 0.4), rng.uniform(y0 + 0.4, y1 - 0.4)])
                yaw = rng.uniform(-np.pi, np.pi)
            ext = 0.5 * (np.abs(np.cos(yaw)) * np.array([w, d]) + np.abs(np.sin(yaw)) * np.array([d, w]))
            box = np.array([pos[0] - ext[0], pos[1] - ext[1], pos[0] + ext[0], pos[1] + ext[1]])
            if box[0] < x0 or box[1] < y0 or box[2] > x1 or box[3] > y1:
                continue
            if any(_overlap_area(box, t) > 0 for t in taken):
                continue
            taken.append(box + np.array([-0.05, -0.05, 0.05, 0.05]))
            for cx, cy, hx, hy, z in supports:
                if rng.random() < 0.8:
                    _clutter(rng, g, cx, cy, hx, hy, z, int(rng.integers(2, 10)))
            b.add_group(g, yaw, (pos[0], pos[1], 0.0))
            break
    floor = SceneBuilder()
    _clutter(rng, floor, 0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.5 * (x1 - x0) - 0.3, 0.5 * (y1 - y0) - 0.3, 0.0,
             int(rng.integers(4, 4 + int(area))))
    b.add_group(floor)
    for axis, coord, a, e, normal in _room_walls(room):  # flat wall decorations: pictures, boards, radiators
        if rng.random() < 0.5 and e - a > 1.5:
            w, h = rng.uniform(0.4, min(2.0, e - a - 0.6)), rng.uniform(0.3, 1.2)
            along, z = rng.uniform(a + 0.3 + w / 2, e - 0.3 - w / 2), rng.uniform(0.3 + h / 2, height - 0.3 - h / 2)
            c = np.zeros(3)
            c[axis], c[1 - axis], c[2] = along, coord, z
            c[:2] += normal * (0.05 + 0.015)
            size = np.zeros(3)
            size[axis], size[1 - axis], size[2] = w, 0.03, h
            b.add_box(c, size)


# --------------------------------------------------------------------------------------------- camera


def camera_pose(position, yaw: float, pitch: float, roll: float) -> np.ndarray:
    """(4, 4) camera-to-world pose: heading ``yaw`` about +z, ``pitch`` up, ``roll`` about the optical axis."""
    rot = rot_z(yaw) @ rot_y(-pitch) @ rot_x(roll) @ _CAM_BASE
    return make_pose(rot, position)


def sample_trajectory(rng, scene: Scene, layout: Layout, cfg: IndoorConfig, near=None, spread: float = 1.5,
                      heading=None, heading_width: float = 2 * np.pi) -> np.ndarray:
    """(F, 4, 4) camera-to-world poses of one hand-held fragment inside a room, free of furniture.

    ``near`` (3,): start within ``spread`` metres (horizontally) of it; ``heading``: initial view heading
    drawn within ``heading_width`` around it. Raises ConfigError when no valid trajectory is found."""
    for _ in range(30):
        if near is None:
            room = layout.rooms[int(rng.integers(len(layout.rooms)))]
            p0 = np.array([rng.uniform(room[0] + 0.5, room[2] - 0.5), rng.uniform(room[1] + 0.5, room[3] - 0.5),
                           rng.uniform(1.2, 1.8)])
        else:
            ang, rad = rng.uniform(-np.pi, np.pi), spread * np.sqrt(rng.random())
            p0 = np.asarray(near, float) + np.array([rad * np.cos(ang), rad * np.sin(ang), rng.normal(0, 0.1)])
            p0[2] = np.clip(p0[2], 1.1, 1.9)
        direction = rng.uniform(-np.pi, np.pi)
        length = rng.uniform(*cfg.trajectory_length)
        s = np.linspace(0.0, 1.0, cfg.num_frames)[:, None]
        wobble = 0.03 * np.sin(2 * np.pi * (s * rng.uniform(0.5, 2.0, 3) + rng.uniform(0, 1, 3)))
        pos = p0 + s * length * np.array([np.cos(direction), np.sin(direction), rng.uniform(-0.15, 0.15)]) + wobble
        room_of = _room_index(layout, pos[0], margin=0.3)
        if room_of < 0 or any(_room_index(layout, p, margin=0.3) != room_of for p in pos[:: max(1, len(pos) // 6)]):
            continue
        if _room_index(layout, pos[-1], margin=0.3) != room_of or scene.occupied(pos, margin=0.25).any():
            continue
        centre = rng.uniform(-np.pi, np.pi) if heading is None else heading
        y0 = _pick_heading(scene, pos[0], rng, centre, heading_width)
        if y0 is None:
            continue
        yaw = y0 + s[:, 0] * rng.uniform(-0.3, 0.3)
        pitch = rng.uniform(-0.7, -0.1) + 0.08 * np.sin(2 * np.pi * s[:, 0] * rng.uniform(0.5, 1.5))
        roll = rng.normal(0, 0.04) + 0.03 * np.sin(2 * np.pi * s[:, 0] * rng.uniform(0.5, 1.5))
        return np.stack([camera_pose(p, a, b, c) for p, a, b, c in zip(pos, yaw, pitch, roll)])
    raise ConfigError("could not place an indoor camera trajectory in the generated apartment")


def _room_index(layout: Layout, p: np.ndarray, margin: float = 0.0) -> int:
    r = layout.rooms
    ok = (p[0] > r[:, 0] + margin) & (p[0] < r[:, 2] - margin) & (p[1] > r[:, 1] + margin) & (p[1] < r[:, 3] - margin)
    return int(np.argmax(ok)) if ok.any() else -1


def _pick_heading(scene: Scene, p: np.ndarray, rng, centre: float, width: float) -> float | None:
    """A heading within ``width`` around ``centre`` whose slightly-down view ray hits something 1-3 m
    away (random among 12 tried), or None."""
    yaws = centre + width * (rng.random() + np.arange(12)) / 12 - width / 2
    dirs = np.stack([np.cos(yaws), np.sin(yaws), np.full(12, -0.3)], 1)
    depth, _ = raycast(np.repeat(p[None], 12, 0), dirs, scene)
    good = np.flatnonzero((depth > 1.0) & (depth < 3.0))
    return float(yaws[rng.choice(good)]) if len(good) else None


def _pixel_rays(cfg: IndoorConfig, rng, n_frames: int, subsample: int):
    """Camera-frame rays (F, h, w, 3) with z = 1, one random sub-pixel offset per frame."""
    h, w = cfg.height // subsample, cfg.width // subsample
    jitter = rng.uniform(0, subsample, (n_frames, 1, 1, 2))
    u = np.arange(w)[None, None, :] * subsample + jitter[..., 0]
    v = np.arange(h)[None, :, None] * subsample + jitter[..., 1]
    u, v = np.broadcast_arrays(u, v)
    return np.stack([(u - cfg.cx) / cfg.fx, (v - cfg.cy) / cfg.fy, np.ones_like(u)], -1)


def render_frames(scene: Scene, poses: np.ndarray, cfg: IndoorConfig, rng, *, subsample: int | None = None,
                  clean: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) float64 of all frames in the FIRST camera's frame (before grid subsampling) and the
    (N,) int64 frame index of each, ascending.

    ``clean`` disables noise and all dropout (the overlap preview and noise-free tests)."""
    sub = subsample or cfg.subsample
    f = len(poses)
    rays = _pixel_rays(cfg, rng, f, sub)  # (F, h, w, 3)
    _, h, w, _ = rays.shape
    order = tile_order(h, w)
    cam = rays.reshape(f, h * w, 3)[:, order]
    dirs = cam @ poses[:, :3, :3].transpose(0, 2, 1)
    origins = np.broadcast_to(poses[:, None, :3, 3], dirs.shape)
    norm = np.linalg.norm(cam, axis=-1)  # range = z * norm
    rng_max = cfg.max_depth * float(norm.max())
    depth, hit, ids = raycast(origins.reshape(-1, 3), dirs.reshape(-1, 3), scene, max_depth=rng_max, return_ids=True)
    z_tiled = np.where(hit, depth, np.inf).reshape(f, h * w) / norm
    z = np.empty_like(z_tiled)
    z[:, order] = z_tiled
    ids_img = np.empty((f, h * w), np.int64)
    ids_img[:, order] = ids.reshape(f, h * w)
    z = z.reshape(f, h, w)
    valid = (z >= cfg.min_depth) & (z <= cfg.max_depth)
    if not clean:
        valid &= rng.random(z.shape) >= cfg.dropout
        edge = _depth_edges(np.where(np.isfinite(z), z, 1e3))
        valid &= ~(edge & (rng.random(z.shape) < cfg.edge_dropout))
        dark = scene.all_tags()[np.maximum(ids_img, 0)].reshape(z.shape) == DARK
        valid &= ~(dark & (rng.random(z.shape) < cfg.dark_dropout))
        if cfg.noise:
            zv = np.where(valid, z, 0.4)
            sigma = np.where(valid, cfg.noise_scale * (0.0012 + 0.0019 * (zv - 0.4) ** 2), 0.0)
            z = z + sigma * rng.standard_normal(z.shape)
    pts_cam = rays * np.where(valid, z, 0.0)[..., None]  # (F, h, w, 3)
    first_inv = relative_transform(poses[0], np.eye(4))
    rel = first_inv @ poses
    pts = pts_cam.reshape(f, h * w, 3) @ rel[:, :3, :3].transpose(0, 2, 1) + rel[:, None, :3, 3]
    pts = pts.reshape(f, h, w, 3)
    return pts[valid], np.nonzero(valid)[0]


def _depth_edges(z: np.ndarray) -> np.ndarray:
    """(F, h, w) bool: a 4-neighbour's depth differs by more than 2 cm + 5 % (missing counts as far)."""
    edge = np.zeros(z.shape, bool)
    thr = 0.02 + 0.05 * z
    for axis in (1, 2):
        diff = np.abs(np.diff(z, axis=axis))
        big_a = diff > np.take(thr, range(z.shape[axis] - 1), axis=axis)
        sl_lo = [slice(None)] * 3
        sl_hi = [slice(None)] * 3
        sl_lo[axis], sl_hi[axis] = slice(0, -1), slice(1, None)
        edge[tuple(sl_lo)] |= big_a
        edge[tuple(sl_hi)] |= big_a
    return edge


def fuse_fragment(points: np.ndarray, frames: np.ndarray, cfg: IndoorConfig) -> tuple[np.ndarray, int]:
    """Grid-subsample frame points (N, 3) (frame index ``frames`` (N,) ascending) to the 3DMatch 2.5 cm
    grid: (M, 3) float64 and the number of leading frames used. With ``point_range`` set, the trajectory is
    cut to the most frames whose fragment stays within ``point_range[1]`` points (3DMatch fragments are
    chunks of frames too)."""
    n_frames = int(frames[-1]) + 1 if len(frames) else 0
    frag = _grid(points, cfg)
    if cfg.point_range is None or len(frag) <= cfg.point_range[1]:
        return frag, n_frames
    lo, hi = 1, n_frames - 1  # largest k in [lo, hi] whose fragment fits, by bisection
    best = None
    while lo <= hi:
        k = (lo + hi) // 2
        cand = _grid(points[: np.searchsorted(frames, k)], cfg)
        if len(cand) <= cfg.point_range[1]:
            best, lo = (cand, k), k + 1
        else:
            hi = k - 1
    return best if best is not None else (frag[:0], 0)


def _grid(points: np.ndarray, cfg: IndoorConfig) -> np.ndarray:
    if cfg.grid == "first":
        return points[grid_first(points, cfg.voxel_size)]
    if cfg.grid == "barycentre":
        return grid_barycentre(points, cfg.voxel_size)
    raise ConfigError(f"unknown grid mode '{cfg.grid}' (expected 'first' or 'barycentre')")


# ------------------------------------------------------------------------------------------- overlap


def visible_from(scene: Scene, points_world: np.ndarray, poses: np.ndarray, cfg: IndoorConfig,
                 tol: float = 0.05) -> np.ndarray:
    """(N,) bool: the world point is inside the depth range and image of at least one of the camera
    ``poses`` (F, 4, 4) and not occluded (the ray to it stops no more than ``tol`` before it)."""
    vis = np.zeros(len(points_world), bool)
    inv = np.stack([relative_transform(p, np.eye(4)) for p in poses])
    cam = points_world @ inv[:, :3, :3].transpose(0, 2, 1) + inv[:, None, :3, 3]
    z = cam[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = cfg.fx * cam[..., 0] / z + cfg.cx
        v = cfg.fy * cam[..., 1] / z + cfg.cy
    ok = (z >= cfg.min_depth) & (z <= cfg.max_depth) & (u >= 0) & (u < cfg.width) & (v >= 0) & (v < cfg.height)
    fi, ni = np.nonzero(ok)
    if len(fi) == 0:
        return vis
    origins = poses[fi, :3, 3]
    delta = points_world[ni] - origins
    dist = np.linalg.norm(delta, axis=1)
    depth, _ = raycast(origins, delta, scene, max_depth=float(dist.max()) + 1.0)
    vis[ni[depth >= dist - tol]] = True
    return vis


def estimate_overlap(scene: Scene, world_a: np.ndarray, poses_a: np.ndarray, world_b: np.ndarray,
                     poses_b: np.ndarray, cfg: IndoorConfig) -> float:
    """Visibility proxy of :func:`overlap_ratio`: min of the fractions of each side's (area-uniform)
    points visible from the other side's key frames."""
    if len(world_a) == 0 or len(world_b) == 0:
        return 0.0
    keys_a, keys_b = _key_frames(poses_a), _key_frames(poses_b)
    a_seen = visible_from(scene, world_a, keys_b, cfg).mean()
    b_seen = visible_from(scene, world_b, keys_a, cfg).mean()
    return float(min(a_seen, b_seen))


def _key_frames(poses: np.ndarray, n: int = 4) -> np.ndarray:
    return poses[np.unique(np.linspace(0, len(poses) - 1, n).round().astype(int))]


# ---------------------------------------------------------------------------------------------- pairs


def render_apartment_fragment(rng: np.random.Generator, cfg: IndoorConfig
                              ) -> tuple[Scene, Layout, np.ndarray | None, np.ndarray | None]:
    """One fresh apartment and one fragment rendered in it: (scene, layout, fragment (N, 3) in its first camera's
    frame, the (K, 4, 4) camera poses fused). Poses None: no trajectory was found (nothing rendered); fragment
    None: its point count is outside ``cfg.point_range``."""
    scene, layout = make_apartment(rng, cfg)
    try:
        poses = _screened_trajectory(rng, scene, layout, cfg)
    except ConfigError:
        return scene, layout, None, None
    frag, k = fuse_fragment(*render_frames(scene, poses, cfg, rng), cfg)
    return scene, layout, (frag if _count_ok(len(frag), cfg) else None), poses[:k]


def make_indoor_pair(seed: int | tuple[int, ...], overlap_range: tuple[float, float] = (0.3, 1.0),
                     config: IndoorConfig | None = None) -> SyntheticPair:
    """A 3DMatch-like pair (ref = fragment A, src = fragment B), bitwise reproducible from ``seed``.

    Raises:
        ConfigError: ``overlap_range`` is not within [0, 1] or no pair reached it in ``max_attempts`` scenes.
    """
    cfg = config or IndoorConfig()
    lo, hi = (float(v) for v in overlap_range)
    if not 0.0 <= lo < hi <= 1.0:
        raise ConfigError(f"overlap_range must satisfy 0 <= low < high <= 1, got {overlap_range}")
    rng = np.random.default_rng(seed)
    renders = 0
    for attempt in range(cfg.max_attempts):
        scene, layout, frag_a, poses_a = render_apartment_fragment(rng, cfg)
        renders += poses_a is not None
        if frag_a is None or poses_a is None:
            continue
        world_a = apply_transform(frag_a, poses_a[0])
        coarse_a = world_a[grid_first(world_a, 0.1)]
        margin = min(0.05, 0.25 * (hi - lo))  # aim inside the range: estimates err by ~0.05
        target = float(np.clip(rng.uniform(lo, hi), lo + margin, hi - margin))
        for _batch in range(3):
            for est, poses_b in _ranked_candidates(rng, scene, layout, poses_a, coarse_a, target, (lo, hi), cfg)[:2]:
                renders += 1
                frag_b, k = fuse_fragment(*render_frames(scene, poses_b, cfg, rng), cfg)
                if not _count_ok(len(frag_b), cfg):
                    continue
                poses_b = poses_b[:k]
                transform = relative_transform(poses_a[0], poses_b[0])
                ov = overlap_ratio(frag_a, frag_b, transform, cfg.overlap_radius)
                if lo <= ov <= hi:
                    meta = {"kind": "indoor", "attempt": attempt, "fragments_rendered": renders,
                            "overlap_estimate": est, "target_overlap": target, "pose_ref": poses_a[0],
                            "pose_src": poses_b[0], "poses_ref": poses_a, "poses_src": poses_b, "scene": scene,
                            "rooms": layout.rooms}
                    return SyntheticPair(frag_a.astype(np.float32), frag_b.astype(np.float32), transform, ov, meta)
    raise ConfigError(f"no indoor pair with overlap in {overlap_range} after {cfg.max_attempts} scenes")


# Fragment points per 20 cm cell of a clean preview, relative to (0.2 / voxel)^2: fitted on generated
# default-setting candidates (correlation 0.96, median error 12 %). Used only to skip hopeless renders.
_COUNT_FACTOR = 1.33


def _preview(scene: Scene, poses: np.ndarray, cfg: IndoorConfig, rng) -> tuple[np.ndarray, float]:
    """Clean low-resolution render of the key frames: its 10 cm subsample (M, 3) in the world frame and
    the predicted point count of the full fragment."""
    prev, _ = render_frames(scene, _key_frames(poses), cfg, rng, subsample=cfg.subsample * 4, clean=True)
    if not len(prev):
        return prev, 0.0
    world = apply_transform(prev, poses[0])
    predicted = _COUNT_FACTOR * len(grid_first(prev, 0.2)) * (0.2 / cfg.voxel_size) ** 2
    return world[grid_first(world, 0.1)], predicted


def _screened_trajectory(rng, scene: Scene, layout: Layout, cfg: IndoorConfig, tries: int = 8) -> np.ndarray:
    """A first-fragment trajectory whose predicted point count reaches ``point_range[0]`` (else the last)."""
    for _ in range(tries):
        poses = sample_trajectory(rng, scene, layout, cfg)
        if cfg.point_range is None or _preview(scene, poses, cfg, rng)[1] >= cfg.point_range[0]:
            break
    return poses


def _ranked_candidates(rng, scene, layout, poses_a, coarse_a, target, overlap_range, cfg) -> list:
    """Second-fragment trajectories near A's, best first: [(estimated overlap, poses (F, 4, 4))].

    Ranked by the distance of the estimate to ``target``, preferring estimates inside ``overlap_range``
    and predicted point counts inside ``point_range``; estimates more than 0.1 outside the range are
    dropped."""
    lo, hi = overlap_range
    ranked = []
    for _ in range(cfg.num_candidates):
        try:
            spread, width = rng.choice([1.0, 2.0, 3.0]), rng.choice([1.0, 2.0, 4.0, 2 * np.pi])
            poses_b = sample_trajectory(rng, scene, layout, cfg, near=poses_a[0, :3, 3], spread=spread,
                                        heading=_heading(poses_a[0]), heading_width=width)
        except ConfigError:
            continue
        coarse_b, predicted = _preview(scene, poses_b, cfg, rng)
        est = estimate_overlap(scene, coarse_a, poses_a, coarse_b, poses_b, cfg) + _ESTIMATE_BIAS
        few = cfg.point_range is not None and predicted < cfg.point_range[0]
        if lo - 0.1 <= est <= hi + 0.1:
            ranked.append((abs(est - target) - (lo <= est <= hi) + few, est, poses_b))
    ranked.sort(key=lambda c: c[0])
    return [(est, poses) for _, est, poses in ranked]


def _heading(pose: np.ndarray) -> float:
    fwd = pose[:3, 2]
    return float(np.arctan2(fwd[1], fwd[0]))


def _count_ok(n: int, cfg: IndoorConfig) -> bool:
    return cfg.point_range is None or cfg.point_range[0] <= n <= cfg.point_range[1]
