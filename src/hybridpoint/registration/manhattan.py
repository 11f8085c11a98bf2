"""Rotation hypotheses from the scene's plane directions, ranked by how well each one lets the clouds overlap.

Rooms and buildings are made of a few plane directions at right angles (floor, walls: a Manhattan frame). Both
clouds' frames are found from their normals, so the rotation between the clouds is, up to a few degrees, one of
the 24 rotations of the cube group taken between the two frames. Where a cloud shows only one plane direction
(a floor, one wall) its frame is free to turn about that normal, and the hypotheses also turn about it in
``TURN_DEGREES`` steps. Each hypothesis is then ranked by the best overlap any translation gives it: occupancy
grids in the reference's frame, one channel per plane direction (floor on floor, wall on wall) and one for the
other points, cross-correlated over all translations by FFT.

Gravity-aligned LiDAR scans (the yaw search) only turn about the vertical: there every ``YAW_STEP_DEGREES`` turn
is ranked the same way (:func:`ranked_yaw_turns`), in a frame of the reference's ground and strongest facade.

The rotation search (:mod:`.rotation_search`) registers the source turned by these hypotheses first, best
ranked first: the model then starts a few degrees from the answer instead of up to 62° (the cube grid alone).
Clouds with too little planar structure (an object, a sphere) give no hypotheses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import fft
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from ..data.grid import grid_subsample
from .confidence import RIVAL_MIN_DEGREES
from .metrics import relative_rotation_error
from .rotation_search import half_turns

NORMAL_GRID = 2.0  # normals on a grid of this many model input voxels
CELL = 6.0  # the overlap grid's cell, in model input voxels
NEIGHBOURS = 16  # normals from this many nearest neighbours
FLAT = 0.05  # a neighbourhood is planar when its smallest covariance eigenvalue is below this share of the middle one
ALIGNED_DEGREES = 10.0  # a normal belongs to a plane direction within this angle
SECOND_AXIS_SHARE = 0.15  # a second direction needs this share of the first one's normals, else it is free
MIN_PLANAR = 200  # fewer planar normals than this: no frame
FIRST_AXIS_SHARE = 0.1  # nor when the strongest direction has fewer of them (uniform normals: 1.5 %)
TURN_DEGREES = 45.0  # steps about a free axis
CHANNEL_DEGREES = 20.0  # a point joins its direction's channel within this angle
OTHER_WEIGHT = 0.3  # weight of the channel of non-planar points in the overlap score
MAX_CELLS_PER_AXIS = 160
YAW_STEP_DEGREES = 10.0  # the yaw turns ranked (the outdoor model tolerates tens of degrees)
_CUBE = Rotation.create_group("O").as_matrix()  # (24, 3, 3)


@dataclass
class PlaneFrame:
    """A cloud's plane directions: ``axes`` (3, 3), columns the strongest direction, the strongest one at right
    angles to it and their cross product; ``free`` when the second direction is too weakly supported to fix the
    frame's turn about the first."""

    axes: np.ndarray
    free: bool


def _fibonacci_hemisphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = i / n
    phi = np.pi * (1.0 + 5.0 ** 0.5) * i
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)  # (n, 3)


_DIRECTIONS = _fibonacci_hemisphere(3000)  # about 2.3° apart


def planar_normals(points: np.ndarray, grid: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(P, 3) points on a ``grid``-sized voxel grid, their (P, 3) unit normals and (P,) bool planarity."""
    p, _ = grid_subsample(np.ascontiguousarray(points, dtype=np.float32), np.array([len(points)]), grid)
    p = p.astype(np.float64)
    k = min(NEIGHBOURS, len(p))
    _, idx = cKDTree(p).query(p, k=k)
    nb = p[idx] - p[idx].mean(axis=1, keepdims=True)  # (P, k, 3)
    w, v = np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))  # ascending eigenvalues
    return p, v[:, :, 0], w[:, 0] < FLAT * w[:, 1]


def _mean_direction(normals: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, int]:
    """The mean of the normals within ``ALIGNED_DEGREES`` of ±d (sign-aligned) and how many there are (d itself
    when there are none)."""
    s = normals @ d
    near = np.abs(s) > np.cos(np.radians(ALIGNED_DEGREES))
    v = (normals[near] * np.sign(s[near])[:, None]).sum(axis=0)
    norm = np.linalg.norm(v)
    return (v / norm if norm > 0 else d), int(near.sum())


def plane_frame(normals: np.ndarray) -> PlaneFrame | None:
    """The frame of (P, 3) planar normals (None when there are fewer than ``MIN_PLANAR``, or no direction
    gathers ``FIRST_AXIS_SHARE`` of them)."""
    if len(normals) < MIN_PLANAR:
        return None
    n = normals[:: max(1, len(normals) // 6000)]
    # Normals within ALIGNED_DEGREES of ±d, for every direction d: |n·d| > cos θ ⇔ chord(d, ±n) < √(2 - 2 cos θ).
    chord = np.sqrt(2.0 - 2.0 * np.cos(np.radians(ALIGNED_DEGREES)))
    votes = cKDTree(np.concatenate([n, -n])).query_ball_point(_DIRECTIONS, chord, return_length=True)  # (3000,)
    d1, c1 = _mean_direction(n, _DIRECTIONS[np.argmax(votes)])
    if c1 < FIRST_AXIS_SHARE * len(n):
        return None
    at_right_angles = np.abs(_DIRECTIONS @ d1) < np.sin(np.radians(ALIGNED_DEGREES))
    if not at_right_angles.any():
        return None
    d2, c2 = _mean_direction(n, _DIRECTIONS[np.argmax(np.where(at_right_angles, votes, -1))])
    d2 = d2 - (d2 @ d1) * d1
    d2 /= np.linalg.norm(d2)
    return PlaneFrame(np.stack([d1, d2, np.cross(d1, d2)], axis=1), c2 < SECOND_AXIS_SHARE * c1)


def _about_x(degrees: float) -> np.ndarray:
    return Rotation.from_euler("x", degrees, degrees=True).as_matrix()


def frame_rotations(ref: PlaneFrame, src: PlaneFrame) -> list[np.ndarray]:
    """(3, 3) rotations (src → ref orientation) that map the source frame's axes onto the reference frame's:
    the 24 of the cube group between the frames, and their turns about a free first axis."""
    turns = [_about_x(a) for a in np.arange(0.0, 90.0 - 1e-9, TURN_DEGREES)]
    out = [ref.axes @ S @ src.axes.T for S in _CUBE]
    if src.free:
        out += [ref.axes @ S @ T @ src.axes.T for S in _CUBE for T in turns[1:]]
    if ref.free:
        out += [ref.axes @ T @ S @ src.axes.T for S in _CUBE for T in turns[1:]]
    unique: list[np.ndarray] = []
    for R in out:
        if all(np.trace(R.T @ U) < 1.0 + 2.0 * np.cos(np.radians(5.0)) for U in unique):
            unique.append(R)
    return unique


def _channels(points: np.ndarray, normals: np.ndarray, planar: np.ndarray) -> np.ndarray:
    """(P,) channel per point: the frame axis (0-2) its normal lies along, or 3 (other)."""
    along = np.abs(normals)
    ch = np.argmax(along, axis=1)
    return np.where(planar & (along.max(axis=1) > np.cos(np.radians(CHANNEL_DEGREES))), ch, 3)


def _occupancy(points: np.ndarray, channels: np.ndarray, cell: float, shape: tuple[int, ...]) -> np.ndarray:
    """(4, *shape) 0/1 grids of ``points`` (P, 3) already shifted to start at the origin."""
    idx = np.floor(points / cell).astype(np.int64)
    flat = np.ravel_multi_index(idx.T, shape, mode="clip") + channels * int(np.prod(shape))
    return (np.bincount(flat, minlength=4 * int(np.prod(shape))) > 0).reshape((4,) + shape).astype(np.float32)


def overlap_scores(ref: tuple[np.ndarray, np.ndarray, np.ndarray], src: tuple[np.ndarray, np.ndarray, np.ndarray],
                   frame: np.ndarray, rotations: list[np.ndarray], cell: float) -> np.ndarray:
    """(K,) for each rotation, the best weighted count of matching occupied cells over all translations.

    ``ref`` / ``src``: (points, normals, planar) from :func:`planar_normals`; ``frame`` (3, 3): the reference's
    axes, in which the grids are laid out.
    """
    weights = np.array([1.0, 1.0, 1.0, OTHER_WEIGHT], dtype=np.float32)[:, None, None, None]
    q_ref = ref[0] @ frame
    ch_ref = _channels(q_ref, ref[1] @ frame, ref[2])
    q_ref = q_ref - q_ref.min(axis=0)
    src_diameter = 2.0 * float(np.linalg.norm(src[0] - src[0].mean(axis=0), axis=1).max())  # any turn fits in it
    cell = max(cell, (np.linalg.norm(q_ref.max(axis=0)) + src_diameter) / MAX_CELLS_PER_AXIS)  # bounds memory
    turned = []  # (points, channels) of the source turned by each rotation, in the reference frame's axes
    for R in rotations:
        M = R.T @ frame  # (3, 3): src coordinates, turned by R, in the reference frame's axes
        q = src[0] @ M
        turned.append((q - q.min(axis=0), _channels(q, src[1] @ M, src[2])))
    src_ext = np.max([q.max(axis=0) for q, _ in turned], axis=0)  # (3,) over all turns (yaw: flat in z)
    ext = np.floor(q_ref.max(axis=0) / cell).astype(int) + np.floor(src_ext / cell).astype(int) + 2
    shape = tuple(fft.next_fast_len(int(n), real=True) for n in ext)  # room for every shift: no wrap-around
    axes = (1, 2, 3)
    ref_spectrum = fft.rfftn(_occupancy(q_ref, ch_ref, cell, shape), axes=axes) * weights
    scores = []
    for q, channels in turned:
        src_spectrum = fft.rfftn(_occupancy(q, channels, cell, shape), axes=axes)
        corr = fft.irfftn((ref_spectrum * np.conj(src_spectrum)).sum(axis=0), s=shape, axes=(0, 1, 2))
        scores.append(float(corr.max()))
    return np.array(scores)


@dataclass
class PlaneHypotheses:
    """``rotations``: (3, 3) source rotations (src → ref orientation, about any centre), best overlap first;
    ``ref_axes`` (3, 3): the reference's plane frame (columns), about which a symmetric room has its twins."""

    rotations: list[np.ndarray]
    ref_axes: np.ndarray

    def rivals(self, R: np.ndarray, count: int = 2, min_degrees: float = RIVAL_MIN_DEGREES) -> list[np.ndarray]:
        """Where a twin of the estimate R (3, 3) would be: its half-turns about the reference's plane axes, then
        the ``count`` best-overlapping hypotheses at least ``min_degrees`` from R."""
        others = [H for H in self.rotations if relative_rotation_error(H, R) >= min_degrees][:count]
        return half_turns(R, self.ref_axes.T) + others


def plane_hypotheses(ref: np.ndarray, src: np.ndarray, grid: float, cell: float) -> PlaneHypotheses | None:
    """The rotations between the clouds' plane frames, best overlap first; None when either cloud has no frame.
    ``grid``: the voxel for normals; ``cell``: the overlap grid's cell."""
    ref_n, src_n = planar_normals(ref, grid), planar_normals(src, grid)
    frames = plane_frame(ref_n[1][ref_n[2]]), plane_frame(src_n[1][src_n[2]])
    if frames[0] is None or frames[1] is None:
        return None
    rotations = frame_rotations(*frames)
    scores = overlap_scores(ref_n, src_n, frames[0].axes, rotations, cell)
    return PlaneHypotheses([rotations[i] for i in np.argsort(-scores, kind="stable")], frames[0].axes)


def _yaw_frame(normals: np.ndarray) -> np.ndarray:
    """(3, 3) columns: the strongest horizontal direction among the (P, 3) planar normals (facades), the one at
    right angles to it, and +z (the ground); the world axes when no normal is horizontal."""
    horizontal = normals[np.abs(normals[:, 2]) < np.sin(np.radians(ALIGNED_DEGREES))]
    if len(horizontal) == 0:
        return np.eye(3)
    angles = np.arctan2(horizontal[:, 1], horizontal[:, 0]) % np.pi
    counts, edges = np.histogram(angles, bins=int(180 / YAW_STEP_DEGREES) * 2, range=(0.0, np.pi))
    a = 0.5 * (edges[np.argmax(counts)] + edges[np.argmax(counts) + 1])
    return Rotation.from_euler("z", a).as_matrix()


def ranked_yaw_turns(ref: np.ndarray, src: np.ndarray, grid: float, cell: float) -> list[np.ndarray]:
    """(3, 3) turns about +z every ``YAW_STEP_DEGREES``, best overlap first (ground on ground, facade on
    facade). ``grid``: the voxel for normals; ``cell``: the overlap grid's cell."""
    ref_n, src_n = planar_normals(ref, grid), planar_normals(src, grid)
    turns = [Rotation.from_euler("z", a, degrees=True).as_matrix()
             for a in np.arange(0.0, 360.0 - 1e-9, YAW_STEP_DEGREES)]
    scores = overlap_scores(ref_n, src_n, _yaw_frame(ref_n[1][ref_n[2]]), turns, cell)
    return [turns[i] for i in np.argsort(-scores, kind="stable")]
