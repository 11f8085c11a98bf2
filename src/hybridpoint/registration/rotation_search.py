"""Rotation search: when the first pass is not confident, register rotated copies of the source and keep the most
confident result.

The learned features are not rotation invariant: a model tolerates source rotations up to some angle around
those it was trained on. The hypotheses cover the rotations a model cannot assume away: any rotation (SO(3):
the 24 rotations of the cube group, at most 62° from any rotation, after the 4 that align the clouds' principal
axes) or, for gravity-aligned LiDAR, yaw steps about the up axis. The pyramid (grid levels, neighbours, hybrid
nodes) is computed once: radius neighbourhoods and ISS saliency do not depend on the orientation, so only the
source coordinates are rotated, about the source centroid, before the network runs again.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from scipy.spatial.transform import Rotation

MODES = ("auto", "on", "off")


def normalize_mode(rotation_search: Any) -> str:
    """``"auto"`` (search when the first pass is not confident), ``"on"`` (always search), ``"off"``."""
    if rotation_search is True:
        return "on"
    if rotation_search is False or rotation_search is None:
        return "off"
    if isinstance(rotation_search, str) and rotation_search.lower() in MODES:
        return rotation_search.lower()
    from ..errors import ConfigError

    raise ConfigError(f"rotation_search must be one of auto, on, off (or True/False), got {rotation_search!r}")


def _farthest_first(rotations: list[np.ndarray]) -> list[np.ndarray]:
    """The rotations reordered so every prefix is spread out (farthest from identity and the ones before)."""
    rots = Rotation.from_matrix(np.stack(rotations))
    chosen: list[int] = []
    dist = rots.magnitude()  # distance to the identity (the first pass)
    for _ in range(len(rotations)):
        i = int(np.argmax(dist))
        chosen.append(i)
        dist = np.minimum(dist, (rots * rots[i].inv()).magnitude())
        dist[chosen] = -1.0
    return [rotations[i] for i in chosen]


def principal_axes_rotations(ref: np.ndarray, src: np.ndarray) -> list[np.ndarray]:
    """The 4 proper rotations that turn the source's principal axes onto the reference's (sign ambiguity)."""
    def axes(p: np.ndarray) -> np.ndarray:
        q = p - p.mean(axis=0)
        return np.linalg.eigh(q.T @ q)[1]  # (3, 3) columns by ascending variance

    A, B = axes(np.asarray(ref, dtype=np.float64)), axes(np.asarray(src, dtype=np.float64))
    out = []
    for signs in ((1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1)):
        R = A @ np.diag(signs) @ B.T
        if np.linalg.det(R) < 0:
            R = A @ np.diag([-s for s in signs]) @ B.T
        out.append(R)
    return out


# Rotation groups as search grids: every rotation is within this many degrees of one of their elements.
GROUPS = {"cube": ("O", 62.1), "icosahedron": ("I", 44.3)}


def so3_hypotheses(ref: np.ndarray, src: np.ndarray, grid: str = "cube") -> list[np.ndarray]:
    """(3, 3) rotations to try after the identity: principal-axes alignments, then the elements of a rotation
    group (``cube``: 24, ``icosahedron``: 60), farthest first."""
    group = [R for R in Rotation.create_group(GROUPS[grid][0]).as_matrix() if not np.allclose(R, np.eye(3))]
    return principal_axes_rotations(ref, src) + _farthest_first(group)


def yaw_hypotheses(step_degrees: float = 45.0) -> list[np.ndarray]:
    """(3, 3) rotations about +z by multiples of ``step_degrees`` (identity excluded), farthest first."""
    angles = np.arange(step_degrees, 360.0 - 1e-9, step_degrees)
    return _farthest_first([Rotation.from_euler("z", a, degrees=True).as_matrix() for a in angles])


def rotation_about(R: np.ndarray, center: np.ndarray) -> np.ndarray:
    """(4, 4) rotation by R about ``center``: x → R (x - c) + c."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = center - R @ center
    return T


def rotate_source(batch: dict, R: np.ndarray, center: np.ndarray) -> dict:
    """A copy of the model-input ``batch`` (one pair: clouds ``[ref, src]``) with every level's source points
    rotated by R about ``center``; indices (neighbours, pooling) are shared, not copied."""
    points = []
    for level_points, lengths in zip(batch["points"], batch["lengths"]):
        n_ref = int(lengths[0])
        Rt = torch.as_tensor(R, dtype=level_points.dtype, device=level_points.device)
        c = torch.as_tensor(center, dtype=level_points.dtype, device=level_points.device)
        src = (level_points[n_ref:] - c) @ Rt.T + c
        points.append(torch.cat([level_points[:n_ref], src], dim=0))
    return {**batch, "points": points}
