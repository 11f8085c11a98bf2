"""Analytic scenes and a vectorised closed-form ray caster (pure NumPy).

A :class:`Scene` holds four primitive kinds, each stored as a float64 parameter table:

- boxes: centre, half extents, yaw about +z (a ray starting inside a box hits its inner faces, so a box
  with the camera inside is a hollow room shell);
- vertical capped cylinders: axis ``(x, y)``, radius, ``z0 .. z1`` (poles, trunks, legs);
- ellipsoids: centre, semi-axes, yaw (spheres have equal axes; crowns, clutter);
- rectangles: centre, unit normal, in-plane axis ``u`` (``v = n x u``), half sizes (``inf`` = a plane).

:func:`raycast` culls primitives per *bundle* of consecutive rays (the bundle's cone against each
primitive's bounding sphere, then its axis ray against the primitive's bounding box grown by the cone's
radius; conservative, see :func:`_bundle_pairs`) and evaluates the closed-form hits only for the
surviving (bundle, primitive) pairs, in chunks that bound memory. Pass rays in a spatially coherent order
(image tiles, see :func:`tile_order`) for effective culling; any order gives the same result.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from ...geometry import apply_transform

_EPS = 1e-6  # hits closer than this along the ray are ignored (rays leaving a surface)
KINDS = ("box", "cylinder", "ellipsoid", "rect")
_WIDTH = {"box": 7, "cylinder": 5, "ellipsoid": 7, "rect": 11}


@dataclass
class SyntheticPair:
    """One registration pair: ``ref_points ≈ transform[:3, :3] @ src_points + transform[:3, 3]`` exactly
    (up to the simulated sensor noise). Points are float32 (N, 3) / (M, 3), ``transform`` float64 (4, 4),
    ``overlap`` the fraction defined by :func:`overlap_ratio`."""

    ref_points: np.ndarray
    src_points: np.ndarray
    transform: np.ndarray
    overlap: float
    meta: dict[str, Any] = field(default_factory=dict)


# ------------------------------------------------------------------------------------------------ scene


@dataclass
class Scene:
    """Primitive tables: ``params[kind]`` is (P_kind, width) float64, ``tags[kind]`` (P_kind,) int8
    material tags (0 plain; the generators define others). Global primitive ids enumerate the kinds in
    :data:`KINDS` order."""

    params: dict[str, np.ndarray]
    tags: dict[str, np.ndarray]

    @property
    def num_primitives(self) -> int:
        return sum(len(self.params[k]) for k in KINDS)

    def offsets(self) -> dict[str, int]:
        """First global id of each kind."""
        out, n = {}, 0
        for k in KINDS:
            out[k] = n
            n += len(self.params[k])
        return out

    def all_tags(self) -> np.ndarray:
        """(P,) int8 tags indexed by global primitive id."""
        return np.concatenate([self.tags[k] for k in KINDS]).astype(np.int8)

    def occupied(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """(N,) bool: points inside a solid primitive (boxes, cylinders, ellipsoids) grown by ``margin``."""
        p = np.asarray(points, np.float64)
        inside = np.zeros(len(p), bool)
        b = self.params["box"]
        if len(b):
            q = p[:, None, :] - b[None, :, :3]
            c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
            x, y = c * q[..., 0] + s * q[..., 1], -s * q[..., 0] + c * q[..., 1]
            local = np.stack([x, y, q[..., 2]], -1)
            inside |= np.all(np.abs(local) <= b[None, :, 3:6] + margin, -1).any(1)
        cy = self.params["cylinder"]
        if len(cy):
            r2 = (p[:, None, 0] - cy[:, 0]) ** 2 + (p[:, None, 1] - cy[:, 1]) ** 2
            z = p[:, None, 2]
            inside |= ((r2 <= (cy[:, 2] + margin) ** 2) & (z >= cy[:, 3] - margin) & (z <= cy[:, 4] + margin)).any(1)
        e = self.params["ellipsoid"]
        if len(e):
            q = p[:, None, :] - e[None, :, :3]
            c, s = np.cos(e[:, 6]), np.sin(e[:, 6])
            x, y = c * q[..., 0] + s * q[..., 1], -s * q[..., 0] + c * q[..., 1]
            local = np.stack([x, y, q[..., 2]], -1) / (e[None, :, 3:6] + margin)
            inside |= ((local**2).sum(-1) <= 1.0).any(1)
        return inside


class SceneBuilder:
    """Collects primitives (optionally in a local frame, see :meth:`add_group`) and builds a :class:`Scene`."""

    def __init__(self) -> None:
        self._rows: dict[str, list[np.ndarray]] = {k: [] for k in KINDS}
        self._tags: dict[str, list[int]] = {k: [] for k in KINDS}

    def _add(self, kind: str, row: list[float], tag: int) -> "SceneBuilder":
        self._rows[kind].append(np.asarray(row, np.float64))
        self._tags[kind].append(int(tag))
        return self

    def add_box(self, center, size, yaw: float = 0.0, tag: int = 0) -> "SceneBuilder":
        """Box of full extents ``size`` (3,) centred at ``center`` (3,), rotated by ``yaw`` rad about +z."""
        return self._add("box", [*center, *(0.5 * np.asarray(size, float)), yaw], tag)

    def add_box_bounds(self, lo, hi, tag: int = 0) -> "SceneBuilder":
        """Axis-aligned box from its min and max corners (3,)."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        return self.add_box(0.5 * (lo + hi), hi - lo, 0.0, tag)

    def add_cylinder(self, x: float, y: float, radius: float, z0: float, z1: float, tag: int = 0) -> "SceneBuilder":
        """Vertical capped cylinder."""
        return self._add("cylinder", [x, y, radius, z0, z1], tag)

    def add_ellipsoid(self, center, radii, yaw: float = 0.0, tag: int = 0) -> "SceneBuilder":
        return self._add("ellipsoid", [*center, *radii, yaw], tag)

    def add_sphere(self, center, radius: float, tag: int = 0) -> "SceneBuilder":
        return self.add_ellipsoid(center, (radius, radius, radius), 0.0, tag)

    def add_rect(self, center, normal, u, half_u: float, half_v: float, tag: int = 0) -> "SceneBuilder":
        """Planar rectangle; ``u`` is projected orthogonal to ``normal``; ``inf`` half sizes give a plane."""
        n = np.asarray(normal, float) / np.linalg.norm(normal)
        u = np.asarray(u, float) - np.dot(u, n) * n
        return self._add("rect", [*center, *n, *(u / np.linalg.norm(u)), half_u, half_v], tag)

    def add_group(self, group: "SceneBuilder", yaw: float = 0.0, offset=(0.0, 0.0, 0.0)) -> "SceneBuilder":
        """Add every primitive of ``group`` rotated by ``yaw`` about +z, then shifted by ``offset`` (3,)."""
        c, s = np.cos(yaw), np.sin(yaw)
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        off = np.asarray(offset, float)
        for kind in KINDS:
            if not group._rows[kind]:
                continue
            rows = np.stack(group._rows[kind]).copy()
            if kind == "cylinder":
                rows[:, :2] = rows[:, :2] @ rot[:2, :2].T + off[:2]
                rows[:, 3:5] += off[2]
            else:
                rows[:, :3] = rows[:, :3] @ rot.T + off
                if kind == "rect":
                    rows[:, 3:6] = rows[:, 3:6] @ rot.T
                    rows[:, 6:9] = rows[:, 6:9] @ rot.T
                else:
                    rows[:, 6] += yaw
            self._rows[kind].extend(rows)
            self._tags[kind].extend(group._tags[kind])
        return self

    def build(self) -> Scene:
        params = {
            k: np.stack(self._rows[k]) if self._rows[k] else np.zeros((0, _WIDTH[k])) for k in KINDS
        }
        tags = {k: np.asarray(self._tags[k], np.int8) for k in KINDS}
        return Scene(params, tags)


# --------------------------------------------------------------------------------------- intersections
# Each kernel takes ray origins and unit directions as component triples of (n, K) arrays and primitive
# rows (n, 1, width); it returns t (n, K), inf where there is no hit with t > _EPS. Component-major arrays
# avoid reductions over a length-3 axis, which NumPy does slowly.

Vec = tuple[np.ndarray, np.ndarray, np.ndarray]


def _local(o: Vec, d: Vec, p: np.ndarray) -> tuple[Vec, Vec]:
    """Rays in the frame of primitives with centre ``p[..., 0:3]`` and yaw ``p[..., 6]``."""
    c, s = np.cos(p[..., 6]), np.sin(p[..., 6])
    qx, qy = o[0] - p[..., 0], o[1] - p[..., 1]
    q = (c * qx + s * qy, c * qy - s * qx, o[2] - p[..., 2])
    return q, (c * d[0] + s * d[1], c * d[1] - s * d[0], d[2])


def _safe(x: np.ndarray) -> np.ndarray:
    """``x`` with near-zero entries replaced by 1e-12, for finite reciprocals in slab tests."""
    return np.where(np.abs(x) < 1e-12, 1e-12, x)


def _slabs(q: Vec, e: Vec, half: Vec) -> tuple[np.ndarray, np.ndarray]:
    """Entry and exit parameters of rays ``q + t e`` through the box ``|x_i| <= half_i``."""
    tnear = tfar = None
    for qi, ei, hi in zip(q, e, half):
        ei = _safe(ei)
        t1, t2 = (-hi - qi) / ei, (hi - qi) / ei
        lo, up = np.minimum(t1, t2), np.maximum(t1, t2)
        tnear = lo if tnear is None else np.maximum(tnear, lo, out=tnear)
        tfar = up if tfar is None else np.minimum(tfar, up, out=tfar)
    return tnear, tfar


def _hit_box(o: Vec, d: Vec, p: np.ndarray) -> np.ndarray:
    q, e = _local(o, d, p)
    tnear, tfar = _slabs(q, e, (p[..., 3], p[..., 4], p[..., 5]))
    t = np.where(tnear > _EPS, tnear, tfar)  # inside: the exit face
    return np.where((tfar >= tnear) & (t > _EPS), t, np.inf)


def _hit_cylinder(o: Vec, d: Vec, p: np.ndarray) -> np.ndarray:
    qx, qy = o[0] - p[..., 0], o[1] - p[..., 1]
    r, z0, z1 = p[..., 2], p[..., 3], p[..., 4]
    a = d[0] * d[0] + d[1] * d[1]
    b = qx * d[0] + qy * d[1]
    disc = b * b - a * (qx * qx + qy * qy - r * r)
    ok = (disc >= 0) & (a > 1e-12)
    sq = np.sqrt(np.where(ok, disc, 0.0))
    a_safe = np.where(ok, a, 1.0)
    best = np.full(qx.shape, np.inf)
    for t in ((-b - sq) / a_safe, (-b + sq) / a_safe):
        z = o[2] + t * d[2]
        best = np.where(ok & (t > _EPS) & (z >= z0) & (z <= z1) & (t < best), t, best)
    dz = _safe(d[2])
    for zc in (z0, z1):
        t = (zc - o[2]) / dz
        rr = (qx + t * d[0]) ** 2 + (qy + t * d[1]) ** 2
        best = np.where((t > _EPS) & (rr <= r * r) & (t < best), t, best)
    return best


def _hit_ellipsoid(o: Vec, d: Vec, p: np.ndarray) -> np.ndarray:
    q, e = _local(o, d, p)
    q = tuple(qi / p[..., 3 + i] for i, qi in enumerate(q))
    e = tuple(ei / p[..., 3 + i] for i, ei in enumerate(e))
    a = e[0] * e[0] + e[1] * e[1] + e[2] * e[2]
    b = q[0] * e[0] + q[1] * e[1] + q[2] * e[2]
    disc = b * b - a * (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] - 1.0)
    sq = np.sqrt(np.maximum(disc, 0.0))
    t1, t2 = (-b - sq) / a, (-b + sq) / a
    t = np.where(t1 > _EPS, t1, t2)
    return np.where((disc >= 0) & (t > _EPS), t, np.inf)


def _hit_rect(o: Vec, d: Vec, p: np.ndarray) -> np.ndarray:
    n, u = p[..., 3:6], p[..., 6:9]
    v = np.cross(n, u)  # (n, 1, 3), per primitive
    w = tuple(o[i] - p[..., i] for i in range(3))
    den = _safe(d[0] * n[..., 0] + d[1] * n[..., 1] + d[2] * n[..., 2])
    t = -(w[0] * n[..., 0] + w[1] * n[..., 1] + w[2] * n[..., 2]) / den
    w = tuple(w[i] + t * d[i] for i in range(3))
    wu = w[0] * u[..., 0] + w[1] * u[..., 1] + w[2] * u[..., 2]
    wv = w[0] * v[..., 0] + w[1] * v[..., 1] + w[2] * v[..., 2]
    inside = (np.abs(wu) <= p[..., 9]) & (np.abs(wv) <= p[..., 10])
    return np.where(inside & (t > _EPS), t, np.inf)


_KERNELS = {"box": _hit_box, "cylinder": _hit_cylinder, "ellipsoid": _hit_ellipsoid, "rect": _hit_rect}


def bounding_spheres(kind: str, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centres (P, 3) and radii (P,) of spheres enclosing each primitive of ``kind`` (rows ``p``)."""
    if kind == "box":
        return p[:, :3], np.linalg.norm(p[:, 3:6], axis=1)
    if kind == "cylinder":
        half_h = 0.5 * (p[:, 4] - p[:, 3])
        centre = np.stack([p[:, 0], p[:, 1], 0.5 * (p[:, 3] + p[:, 4])], 1)
        return centre, np.hypot(p[:, 2], half_h)
    if kind == "ellipsoid":
        return p[:, :3], p[:, 3:6].max(1)
    return p[:, :3], np.hypot(p[:, 9], p[:, 10])


def bounding_boxes(kind: str, p: np.ndarray) -> np.ndarray:
    """(P, 7) oriented boxes (centre, half extents, yaw) enclosing each primitive."""
    out = np.zeros((len(p), 7))
    if kind in ("box", "ellipsoid"):
        out[:] = p[:, :7]
    elif kind == "cylinder":
        out[:, :3] = np.stack([p[:, 0], p[:, 1], 0.5 * (p[:, 3] + p[:, 4])], 1)
        out[:, 3:6] = np.stack([p[:, 2], p[:, 2], 0.5 * (p[:, 4] - p[:, 3])], 1)
    else:
        u, v = p[:, 6:9], np.cross(p[:, 3:6], p[:, 6:9])
        with np.errstate(invalid="ignore"):  # inf * 0 on infinite planes
            out[:, 3:6] = np.nan_to_num(np.abs(u) * p[:, 9:10], nan=0.0)
            out[:, 3:6] += np.nan_to_num(np.abs(v) * p[:, 10:11], nan=0.0)
        out[:, :3] = p[:, :3]
    return out


# ------------------------------------------------------------------------------------------- ray caster


def raycast(
    origins: np.ndarray,
    dirs: np.ndarray,
    scene: Scene,
    *,
    max_depth: float = np.inf,
    bundle_size: int = 64,
    max_pairs: int = 1 << 19,
    return_ids: bool = False,
) -> tuple[np.ndarray, ...]:
    """Nearest hit of each ray over all primitives of ``scene``.

    Args:
        origins: (R, 3) ray origins; dirs: (R, 3) directions (normalised here).
        max_depth: hits farther than this count as misses (also used for culling).
        bundle_size: consecutive rays culled together; max_pairs: bound on ray-primitive tests per chunk.
        return_ids: also return the global id of the hit primitive.

    Returns:
        depth (R,) float64 distance along the unit direction (``inf`` on a miss), hit (R,) bool, and with
        ``return_ids`` ids (R,) int64 (-1 on a miss).
    """
    o = np.asarray(origins, np.float64).reshape(-1, 3)
    d = np.asarray(dirs, np.float64).reshape(-1, 3)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    n_rays, k = len(o), int(bundle_size)
    n_b = -(-n_rays // k)
    pad = n_b * k - n_rays
    if pad:  # pad with copies of the last ray; their results are discarded
        o = np.concatenate([o, np.repeat(o[-1:], pad, 0)])
        d = np.concatenate([d, np.repeat(d[-1:], pad, 0)])
    oc, dc = o.T.reshape(3, n_b, k), d.T.reshape(3, n_b, k)  # component-major copies
    centre = oc.mean(2).T  # (B, 3)
    spread = np.sqrt(sum((oc[i] - centre[:, i : i + 1]) ** 2 for i in range(3))).max(1)
    axis = dc.sum(2).T
    norm = np.linalg.norm(axis, axis=1, keepdims=True)
    axis = axis / np.maximum(norm, 1e-12)
    cos_min = sum(dc[i] * axis[:, i : i + 1] for i in range(3)).min(1)
    half = np.where(norm[:, 0] < 1e-9, np.pi, np.arccos(np.clip(cos_min, -1.0, 1.0)))

    best = np.full((n_b, k), np.inf)
    ids = np.full((n_b, k), -1, np.int64)
    offsets = scene.offsets()
    for kind in KINDS:
        prm = scene.params[kind]
        if not len(prm):
            continue
        b_idx, p_idx = _bundle_pairs(centre, spread, axis, half, kind, prm, max_depth)
        step = max(1, max_pairs // k)
        for s in range(0, len(b_idx), step):
            bb, pp = b_idx[s : s + step], p_idx[s : s + step]
            og, dg = oc[:, bb], dc[:, bb]
            t = _KERNELS[kind]((og[0], og[1], og[2]), (dg[0], dg[1], dg[2]), prm[pp][:, None, :])  # (n, K)
            ub, start, inv = np.unique(bb, return_index=True, return_inverse=True)
            tmin = np.minimum.reduceat(t, start, axis=0)
            better = tmin < best[ub]
            if return_ids:
                rr, cc = np.nonzero((t == tmin[inv]) & np.isfinite(t))
                cand = np.full(tmin.shape, -1, np.int64)
                cand[inv[rr], cc] = pp[rr] + offsets[kind]
                ids[ub] = np.where(better, cand, ids[ub])
            best[ub] = np.where(better, tmin, best[ub])
    depth = best.reshape(-1)[:n_rays]
    depth = np.where(depth <= max_depth, depth, np.inf)
    hit = np.isfinite(depth)
    if return_ids:
        return depth, hit, np.where(hit, ids.reshape(-1)[:n_rays], -1)
    return depth, hit


def _bundle_pairs(centre, spread, axis, half, kind, prm, max_depth) -> tuple[np.ndarray, np.ndarray]:
    """(bundle, primitive) index pairs, sorted by bundle, that may hit: a conservative culling.

    A ray ``o_i + t d_i`` of a bundle stays within ``spread + t * |d_i - axis|`` of the bundle's axis ray
    ``centre + t * axis``, and ``|d_i - axis| <= 2 sin(half / 2)``. So (1) the primitive's bounding sphere
    must meet the cone of half angle ``half`` widened by the spread, and (2) the axis ray must meet the
    primitive's bounding box grown by that radius at the largest possible hit distance ``D`` (the far side
    of the bounding sphere, or ``max_depth``), for some ``t`` in ``[0, D]``."""
    bc, br = bounding_spheres(kind, prm)
    v = [bc[None, :, i] - centre[:, i : i + 1] for i in range(3)]  # (B, P) each
    dist = np.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2)
    rad = br[None, :] + spread[:, None]
    with np.errstate(invalid="ignore", divide="ignore"):
        inv_dist = 1.0 / np.maximum(dist, 1e-12)
        cos_ang = (v[0] * axis[:, 0:1] + v[1] * axis[:, 1:2] + v[2] * axis[:, 2:3]) * inv_dist
        ang = np.arccos(np.clip(cos_ang, -1.0, 1.0))
        slack = np.arcsin(np.clip(rad * inv_dist, 0.0, 1.0))
    b_idx, p_idx = np.nonzero(((dist <= rad) | (ang <= half[:, None] + slack)) & (dist - rad <= max_depth))
    box = bounding_boxes(kind, prm)[p_idx][:, None, :]  # (M, 1, 7), the layout of a box row
    far = np.minimum(max_depth, dist[b_idx, p_idx] + rad[b_idx, p_idx])
    chord = 2.0 * np.sin(0.5 * half[b_idx])
    grow = spread[b_idx] + np.where(chord > 0, far * chord, 0.0)
    origin = tuple(centre[b_idx, i : i + 1] for i in range(3))
    q, e = _local(origin, tuple(axis[b_idx, i : i + 1] for i in range(3)), box)
    with np.errstate(invalid="ignore", over="ignore"):
        tnear, tfar = _slabs(q, e, tuple(box[..., 3 + i] + grow[:, None] for i in range(3)))
    keep = ((tnear <= tfar) & (tfar >= 0) & (tnear <= far[:, None]))[:, 0]
    return b_idx[keep], p_idx[keep]


def tile_order(height: int, width: int, tile: int = 8) -> np.ndarray:
    """Permutation of the ``height * width`` row-major pixel indices listing ``tile x tile`` blocks one
    after another, so that consecutive rays form compact bundles for :func:`raycast`."""
    r, c = np.divmod(np.arange(height * width), width)
    key = ((r // tile) * (-(-width // tile)) + c // tile) * tile * tile + (r % tile) * tile + c % tile
    return np.argsort(key, kind="stable")


# ------------------------------------------------------------------------------- grids, poses, overlap


def grid_first(points: np.ndarray, voxel: float) -> np.ndarray:
    """Indices (M,) ascending of the first point of each ``floor(p / voxel)`` cell (Predator's 3DMatch)."""
    keys = _cell_keys(points, voxel)
    _, first = np.unique(keys, return_index=True)
    return np.sort(first)


def grid_barycentre(points: np.ndarray, voxel: float) -> np.ndarray:
    """(M, 3) barycentres of the points of each ``floor(p / voxel)`` cell, cells in key order."""
    keys = _cell_keys(points, voxel)
    _, inv, counts = np.unique(keys, return_inverse=True, return_counts=True)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inv, points)
    return sums / counts[:, None]


def _cell_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    cells = np.floor(np.asarray(points, np.float64) / voxel).astype(np.int64)
    cells -= cells.min(0)
    dims = cells.max(0) + 1
    return (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]


def overlap_ratio(ref: np.ndarray, src: np.ndarray, transform: np.ndarray, radius: float) -> float:
    """``min`` over both directions of the fraction of points with a partner within ``radius`` once src is
    mapped by ``transform`` (ref = R @ src + t). This is the 3DMatch-style ratio the project quotes; on four
    real 3DMatch test pairs with ``radius = 0.0375`` it is 0.005-0.035 below the metadata value."""
    moved = apply_transform(src, transform)
    d_src, _ = cKDTree(ref).query(moved, distance_upper_bound=radius)
    d_ref, _ = cKDTree(moved).query(ref, distance_upper_bound=radius)
    return float(min(np.isfinite(d_src).mean(), np.isfinite(d_ref).mean()))


def rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
