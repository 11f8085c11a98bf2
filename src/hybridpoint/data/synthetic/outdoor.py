"""KITTI-like synthetic pairs: procedural streets scanned by a simulated 64-beam spinning LiDAR.

The street runs along +x: a ground plane, kerbed sidewalks (with driveway gaps), rows of buildings of random
width/depth/height with balconies, parked cars and vans (body, cabin, wheels), a few cars in the lanes,
poles with lamp arms, signs, trees (trunk cylinder + a cluster of ellipsoid crowns), hedges, bushes and
street clutter. Vegetation primitives carry the :data:`VEGETATION` tag and get extra range noise, like
leaves.

The LiDAR (HDL-64-like) sits ``sensor_height`` = 1.73 m above the ground, KITTI axes (x forward, y left,
z up): two blocks of ``num_beams / 2`` beams, +2 deg .. -8.33 deg and -8.83 deg .. -24.8 deg, ``azimuth_steps``
columns per turn (random phase per scan), 80 m range, Gaussian range noise (2 cm), returns closer than 2 m
(the ego car) dropped, random dropout. Each scan is voxelised on the 0.3 m grid (barycentre of each cell,
as GeoTransformer's ``downsampled/*.npy``).

A pair is two scans ``pair_distance`` (10-12 m) apart along the street with a small lateral offset and yaw;
like GeoTransformer's KITTI metadata, ref (``pcd0``) is the later scan and ``ref = R @ src + t`` exactly.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ...config import get_config
from ...geometry import make_pose, relative_transform
from .scenes import (
    Scene,
    SceneBuilder,
    SyntheticPair,
    grid_barycentre,
    overlap_ratio,
    raycast,
    rot_x,
    rot_y,
    rot_z,
    tile_order,
)

VEGETATION = 1  # material tag: foliage, noisy returns


@dataclass
class OutdoorConfig:
    """LiDAR, street and pair settings (defaults: KITTI-like; tests lower ``azimuth_steps``)."""

    num_beams: int = 64
    elevation_deg: tuple[float, float, float, float] = (2.0, -8.33, -8.83, -24.8)  # upper / lower block
    azimuth_steps: int = 1800
    max_range: float = 80.0
    min_range: float = 2.0
    range_noise: float = 0.02
    vegetation_noise: float = 0.08
    dropout: float = 0.03
    sensor_height: float = 1.73
    noise: bool = True
    voxel_size: float = field(default_factory=lambda: get_config("kitti").pyramid.init_voxel_size)
    overlap_radius_factor: float = 1.5  # overlap radius = 1.5 voxels = 0.45 m
    pair_distance: tuple[float, float] = (10.0, 12.0)
    lateral_offset: float = 0.5  # max |dy| between the two scans (m)
    yaw_deg: float = 5.0  # max |yaw| difference
    tilt_deg: float = 0.5  # max |roll|, |pitch| of each scan
    street_extent: tuple[float, float] = (-100.0, 115.0)  # x range of generated objects, scan A at x = 0

    @property
    def overlap_radius(self) -> float:
        return self.overlap_radius_factor * self.voxel_size

    def elevations(self) -> np.ndarray:
        """(num_beams,) beam elevations in radians, top first."""
        hi, mid_hi, mid_lo, lo = self.elevation_deg
        n_up = self.num_beams // 2
        upper, lower = np.linspace(hi, mid_hi, n_up), np.linspace(mid_lo, lo, self.num_beams - n_up)
        return np.radians(np.concatenate([upper, lower]))


# --------------------------------------------------------------------------------------------- street


@dataclass
class Street:
    """Layout of a generated street: road half width and the y of the ego lane's centre (metres)."""

    road_half: float
    lane_y: float


def make_street(rng: np.random.Generator, config: OutdoorConfig | None = None,
                clear_span: tuple[float, float] = (-10.0, 30.0)) -> tuple[Scene, Street]:
    """A random street scene; the ego lane is kept free of obstacles over ``clear_span`` (x, metres).

    Each side of the road gets a style: ``urban`` (near-contiguous blocks at the sidewalk), ``residential``
    (detached houses set back behind hedges or fences, gardens with trees, a second row behind) or ``open``
    (park / field: trees, bushes, fences). Cross streets cut through both sides."""
    cfg = config or OutdoorConfig()
    x0, x1 = cfg.street_extent
    b = SceneBuilder()
    b.add_rect((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), (1.0, 0.0, 0.0), np.inf, np.inf)
    road_half = rng.uniform(3.5, 7.5)
    parking = {side: road_half >= 5.0 and rng.random() < 0.8 for side in (-1.0, 1.0)}
    lane_y = -0.5 * (road_half - 2.3 * parking[-1.0]) + rng.uniform(-0.2, 0.2)
    crossings = []
    for x in np.cumsum(rng.uniform(40.0, 120.0, 4)) + x0 - 20.0:
        crossings.append((x, x + rng.uniform(8.0, 16.0)))
    for side in (-1.0, 1.0):
        walk, kerb = rng.uniform(2.0, 5.0), rng.uniform(0.1, 0.18)
        style = rng.choice(["urban", "residential", "open"], p=[0.4, 0.45, 0.15])
        for s0, s1 in _free_spans(x0, x1, crossings):
            _sidewalk(b, rng, side, road_half, walk, kerb, s0, s1)
            _roadside(b, rng, side, road_half + walk, s0, s1, style)
            if parking[side]:
                _parked_cars(b, rng, side, road_half, s0, s1)
            _street_furniture(b, rng, side, road_half, walk, kerb, s0, s1)
    for _ in range(int(rng.integers(0, 5))):  # cars in the lanes, away from the ego path
        x = rng.uniform(x0, x1)
        y = rng.choice([lane_y, -lane_y]) + rng.normal(0, 0.2)
        if y * lane_y > 0 and clear_span[0] - 5 < x < clear_span[1] + 5:
            continue
        _car(b, rng, x, y, rng.normal(0, 0.05) + (np.pi if y > 0 else 0.0))
    return b.build(), Street(road_half, lane_y)


def _free_spans(x0: float, x1: float, gaps: list[tuple[float, float]]) -> list[tuple[float, float]]:
    spans, x = [], x0
    for g0, g1 in gaps:
        if g0 > x:
            spans.append((x, min(g0, x1)))
        x = max(x, g1)
    if x < x1:
        spans.append((x, x1))
    return [sp for sp in spans if sp[1] - sp[0] > 1.0]


def _sidewalk(b, rng, side, road_half, walk, kerb, x0, x1) -> None:
    x = x0
    while x < x1:
        seg = rng.uniform(15.0, 60.0)
        e = min(x + seg, x1)
        b.add_box_bounds((x, min(side * road_half, side * (road_half + walk)), 0.0),
                         (e, max(side * road_half, side * (road_half + walk)), kerb))
        x = e + (rng.uniform(3.0, 6.0) if rng.random() < 0.5 else 0.0)  # driveway: kerb gap


def _roadside(b, rng, side, y_line, x0, x1, style) -> None:
    """Buildings, plots and vegetation beyond the sidewalk (``y_line`` = |y| of its outer edge)."""
    x = x0
    while x < x1:
        w = min(rng.uniform(8.0, 30.0) if style == "urban" else rng.uniform(10.0, 25.0), x1 - x)
        if w < 3.0:
            break
        if style == "urban":
            setback = rng.uniform(0.0, 2.0) if rng.random() < 0.4 else 0.0
            _building(b, rng, x, w, side * (y_line + setback), side, rng.uniform(8.0, 20.0), rng.uniform(6.0, 25.0))
            x += w + (rng.uniform(2.0, 10.0) if rng.random() < 0.3 else 0.0)
            continue
        if rng.random() < 0.8:  # hedge, fence or low wall at the plot line
            tag = VEGETATION if rng.random() < 0.5 else 0
            size = (w - 0.5, rng.uniform(0.05, 0.8), rng.uniform(0.6, 1.8))
            b.add_box((x + w / 2, side * (y_line + 0.3), 0.5), size, tag=tag)
        if style == "residential" and rng.random() < 0.85:
            hw = w * rng.uniform(0.5, 0.8)
            setback = rng.uniform(3.0, 9.0)
            _building(b, rng, x + (w - hw) / 2, hw, side * (y_line + setback), side, rng.uniform(7.0, 12.0),
                      rng.uniform(4.0, 10.0))
            if rng.random() < 0.5:  # second row behind
                back = side * (y_line + setback + rng.uniform(20.0, 30.0))
                _building(b, rng, x + rng.uniform(0, w / 2), w * rng.uniform(0.3, 0.6), back,
                          side, rng.uniform(7.0, 12.0), rng.uniform(4.0, 12.0))
            if rng.random() < 0.4:  # car in the driveway
                drive_y = side * (y_line + rng.uniform(3.0, setback + 1.0))
                _car(b, rng, x + rng.uniform(1.0, 3.0), drive_y, np.pi / 2 + rng.normal(0, 0.1))
        for _ in range(int(rng.integers(2, 9 if style == "residential" else 16))):  # garden / park trees, bushes
            tx, ty = x + rng.uniform(0.5, w - 0.5), side * (y_line + rng.uniform(1.0, 20.0))
            if rng.random() < 0.6:
                _tree(b, rng, tx, ty)
            else:
                radii = rng.uniform(0.5, 1.5, 3) * (1, 1, 0.8)
                b.add_ellipsoid((tx, ty, 0.5), radii, rng.uniform(0, np.pi), tag=VEGETATION)
        x += w
    x = x0
    while style != "urban" and x < x1:  # background row closing off the far views
        w = rng.uniform(10.0, 30.0)
        _building(b, rng, x, min(w, x1 - x), side * (y_line + rng.uniform(30.0, 45.0)), side, rng.uniform(8.0, 15.0),
                  rng.uniform(5.0, 15.0))
        x += w + rng.uniform(0.0, 10.0)


def _building(b, rng, x, w, near_y, side, depth, height) -> None:
    """Box building spanning ``x .. x + w``, its facade at ``near_y``, extending away from the road."""
    b.add_box((x + w / 2, near_y + side * depth / 2, height / 2), (w, depth, height), rng.normal(0.0, 0.02))
    if rng.random() < 0.35:  # balconies
        step = rng.uniform(4.0, 7.0)
        for z in np.arange(3.0, height - 1.0, 3.0):
            for bx in np.arange(x + 2.0, x + w - 2.0, step):
                b.add_box((bx, near_y - side * 0.6, z), (rng.uniform(1.5, 3.0), 1.2, 1.0))
    if rng.random() < 0.3 and height > 4.0:  # awning / shop front
        b.add_box((x + w / 2, near_y - side * 1.0, 3.0), (w * rng.uniform(0.4, 0.9), 2.0, 0.2))


def _car(b, rng, x, y, yaw) -> None:
    g = SceneBuilder()
    van = rng.random() < 0.15
    if van:
        length, width = rng.uniform(5.0, 7.0), rng.uniform(2.0, 2.3)
    else:
        length, width = rng.uniform(3.8, 4.9), rng.uniform(1.7, 1.95)
    top = rng.uniform(2.2, 2.8) if van else rng.uniform(0.95, 1.1)
    g.add_box((0.0, 0.0, 0.3 + (top - 0.3) / 2), (length, width, top - 0.3))
    if not van:
        cab = length * rng.uniform(0.45, 0.6)
        g.add_box((-0.05 * length, 0.0, top + 0.25), (cab, width - 0.12, rng.uniform(0.4, 0.55)))
    for sx in (-1, 1):
        for sy in (-1, 1):
            g.add_box((sx * (length / 2 - 0.75), sy * (width / 2 - 0.12), 0.3), (0.62, 0.22, 0.6))
    b.add_group(g, yaw, (x, y, 0.0))


def _parked_cars(b, rng, side, road_half, x0, x1) -> None:
    x = x0
    while x < x1:
        if rng.random() < 0.55:
            y = side * (road_half - rng.uniform(1.0, 1.3))
            _car(b, rng, x + 2.5, y, rng.normal(0, 0.04) + rng.choice([0, np.pi]))
            x += 5.0 + rng.uniform(0.5, 3.0)
        else:
            x += rng.uniform(3.0, 12.0)


def _tree(b, rng, x, y) -> None:
    h = rng.uniform(2.0, 4.0)
    b.add_cylinder(x, y, rng.uniform(0.12, 0.3), 0.0, h + 0.5)
    crown = rng.uniform(1.2, 3.0)
    for _ in range(int(rng.integers(2, 6))):
        c = (x + rng.normal(0, 0.5 * crown), y + rng.normal(0, 0.5 * crown), h + crown + rng.normal(0, 0.4 * crown))
        b.add_ellipsoid(c, crown * rng.uniform(0.5, 1.0, 3), rng.uniform(0, np.pi), tag=VEGETATION)


def _street_furniture(b, rng, side, road_half, walk, kerb, x0, x1) -> None:
    edge = side * (road_half + 0.4)
    for x in np.cumsum(rng.uniform(15.0, 35.0, 20)) + x0:  # poles and street lamps
        if x > x1:
            break
        h = rng.uniform(4.0, 9.0)
        b.add_cylinder(x, edge, rng.uniform(0.06, 0.15), 0.0, h)
        if rng.random() < 0.5:
            b.add_box((x, edge - side * 0.8, h - 0.1), (0.3, 1.6, 0.15))
    for x in np.cumsum(rng.uniform(4.0, 12.0, 60)) + x0:  # trees, bushes, signs, bins
        if x > x1:
            break
        u, y = rng.random(), side * (road_half + rng.uniform(0.8, max(1.0, walk - 0.5)))
        if u < 0.45:
            _tree(b, rng, x, y)
        elif u < 0.65:
            radii = rng.uniform(0.4, 1.2, 3) * (1, 1, 0.7)
            b.add_ellipsoid((x, y, kerb + 0.4), radii, rng.uniform(0, np.pi), tag=VEGETATION)
        elif u < 0.8:
            b.add_cylinder(x, edge, 0.04, 0.0, 2.6)
            b.add_box((x, edge, 2.3), (0.05, rng.uniform(0.5, 0.9), rng.uniform(0.5, 0.9)))
        else:
            b.add_cylinder(x, y, rng.uniform(0.2, 0.4), kerb, kerb + rng.uniform(0.6, 1.1))


# -------------------------------------------------------------------------------------------- scanner


def scan_pose(x: float, y: float, yaw: float, roll: float, pitch: float, height: float) -> np.ndarray:
    """(4, 4) sensor-to-world pose of the LiDAR at ``(x, y, height)``."""
    return make_pose(rot_z(yaw) @ rot_y(pitch) @ rot_x(roll), (x, y, height))


def render_scan(scene: Scene, pose: np.ndarray, cfg: OutdoorConfig, rng: np.random.Generator) -> np.ndarray:
    """Raw LiDAR points (N, 3) float64 in the sensor frame."""
    el = cfg.elevations()
    az = np.arange(cfg.azimuth_steps) * (2 * np.pi / cfg.azimuth_steps) + rng.uniform(0, 2 * np.pi / cfg.azimuth_steps)
    el_g, az_g = np.meshgrid(el, az, indexing="ij")
    order = tile_order(len(el), len(az))
    el_g, az_g = el_g.reshape(-1)[order], az_g.reshape(-1)[order]
    local = np.stack([np.cos(el_g) * np.cos(az_g), np.cos(el_g) * np.sin(az_g), np.sin(el_g)], 1)
    dirs = local @ pose[:3, :3].T
    origins = np.broadcast_to(pose[:3, 3], dirs.shape)
    depth, hit, ids = raycast(origins, dirs, scene, max_depth=cfg.max_range, return_ids=True)
    r = np.where(hit, depth, 0.0)
    if cfg.noise:
        veg = scene.all_tags()[np.maximum(ids, 0)] == VEGETATION
        sigma = cfg.range_noise + np.where(veg, cfg.vegetation_noise, 0.0)
        r = r + sigma * rng.standard_normal(len(r))
        hit &= rng.random(len(r)) >= cfg.dropout
    keep = hit & (r >= cfg.min_range) & (r <= cfg.max_range)
    return local[keep] * r[keep, None]


def voxelize_scan(points: np.ndarray, cfg: OutdoorConfig) -> np.ndarray:
    """(M, 3) float64 barycentres on the ``voxel_size`` grid."""
    return grid_barycentre(points, cfg.voxel_size)


def make_outdoor_pair(seed: int | tuple[int, ...], config: OutdoorConfig | None = None) -> SyntheticPair:
    """A KITTI-like pair (ref = the later scan, src = the earlier one), bitwise reproducible from ``seed``."""
    cfg = config or OutdoorConfig()
    rng = np.random.default_rng(seed)
    dist = rng.uniform(*cfg.pair_distance)
    scene, street = make_street(rng, cfg, clear_span=(-10.0, dist + 15.0))
    tilt = np.radians(cfg.tilt_deg)
    yaw_a = rng.normal(0.0, np.radians(cfg.yaw_deg) / 3)
    yaw_b = yaw_a + rng.uniform(-1.0, 1.0) * np.radians(cfg.yaw_deg)
    dy = rng.uniform(-cfg.lateral_offset, cfg.lateral_offset)
    pose_src = scan_pose(0.0, street.lane_y, yaw_a, *rng.uniform(-tilt, tilt, 2), cfg.sensor_height)
    pose_ref = scan_pose(dist, street.lane_y + dy, yaw_b, *rng.uniform(-tilt, tilt, 2), cfg.sensor_height)
    src = voxelize_scan(render_scan(scene, pose_src, cfg, rng), cfg)
    ref = voxelize_scan(render_scan(scene, pose_ref, cfg, rng), cfg)
    transform = relative_transform(pose_ref, pose_src)
    ov = overlap_ratio(ref, src, transform, cfg.overlap_radius)
    meta = {"kind": "outdoor", "distance": float(np.linalg.norm(transform[:3, 3])), "pose_ref": pose_ref,
            "pose_src": pose_src, "scene": scene, "road_half_width": street.road_half}
    return SyntheticPair(ref.astype(np.float32), src.astype(np.float32), transform, ov, meta)
