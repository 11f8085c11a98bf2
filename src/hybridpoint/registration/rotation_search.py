"""Rotation search: when the first pass is not confident, register rotated copies of the source and keep the most
confident result.

The learned features are not rotation invariant: a model tolerates source rotations up to some angle around
those it was trained on. Two things widen that:

* **Follow-ups.** A pass that is not confident is often roughly right in rotation (tens of degrees off), and the
  model is at its best on a source already facing the reference. So the source is turned by the pass's own
  estimate and registered again, up to ``max_followups`` times, while the estimate keeps moving to rotations
  not tried yet. Where ranked seeds exist (plane frames, yaw overlap), the first pass's follow-up waits behind
  the best-ranked seed, which is the better bet when that pass did not succeed.
* **Seeds.** Where a chain of follow-ups does not converge, the next one starts from a rotation that covers what
  the model cannot assume away: any rotation (SO(3): first the rotations between the clouds' plane frames, best
  overlap first (:mod:`.manhattan`), then the 4 rotations that align the clouds' principal axes and the 24 of the
  cube group, at most 62° from any rotation) or, for gravity-aligned LiDAR, the ``RANKED_YAW_SEEDS`` turns about
  the up axis that let the clouds overlap best (:func:`.manhattan.ranked_yaw_turns`), then 45° yaw steps.
* **Rivals.** Rooms and streets are often nearly symmetric, and a half-turned source can fit almost as well as
  the right one. Any success but a first pass of ``DECISIVE`` confidence is therefore checked against its
  half-turns about the reference's principal axes and the principal-axes alignments (``rival_rotations``; with
  plane frames ``PlaneHypotheses.rivals``), and the answer's confidence is capped by its margin over the best
  distinct rival, both before the search bar (``confidence.with_rivals``).
* **A higher bar.** Among many hypotheses a wrong one fits well by chance more often than a single pass does,
  so a search pass's confidence is put on the single-pass scale by ``confidence.found_by_search``: it needs
  ``SEARCH_BAR`` (0.65) to count as a success.

The pyramid (grid levels, neighbours, hybrid nodes) is computed once: radius neighbourhoods and ISS saliency do
not depend on the orientation, so only the source coordinates are rotated, about the source centroid, before
the network runs again.

A rotation-invariant model (``backbone.local_frames``) answers the same for the same points turned, so none of
the above helps it. What still changes its answer is the sampling: a turned scan falls on another voxel grid,
and its nodes and normals differ a little. So for such a model the search registers the source turned by each of
``RESAMPLE_TURNS`` and voxelised again (:func:`resample_rotations`), with the same higher bar.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from .metrics import relative_rotation_error

MODES = ("auto", "on", "off")
DECISIVE = 0.9  # a first pass this confident ends "auto"; any other success is checked against rivals
MAX_PASSES = 48  # network passes a search may run (the first one included)
# The same when the clouds' plane frames give precise seeds. Chosen on synthetic rooms: every one of 50 held-out
# pairs (seed 9000, turned 0-180°) was right and flagged within 12 passes, none of 12 negatives flagged at any
# budget from 8 to 48, and the answers on 9 low-overlap rooms (10-30 %, seed 9300) the same at every budget from 16
# to 48 (right on none; benchmarks/bench_search_budget.py prints these).
PLANE_MAX_PASSES = 24
RANKED_YAW_SEEDS = 4  # yaw search: the best-overlapping turns tried before the 45° steps
# Invariant models: (axis, degrees) of the turns whose resampled sources are registered after a first pass that is
# not decisive. Chosen on synthetic rooms with the indoor-lrf stage's step 3,000 (seed 9600, 40 cases, each pass
# scored on its own resampled points): one pass was right on 36, with the first turn 39, with both 40, and a third
# and fourth turn added nothing. As built (every pass scored on the same source points) the default call was right
# on 39 and flagged 35 (one pass: 36 / 33), 42 / 40 with one wrong flag on 48 pairs of 30-60 % overlap (38 / 37 / 2),
# 15 / 3 on 48 of 10-30 % (the same), and flagged none of 60 synthetic negatives (highest 0.46).
RESAMPLE_TURNS = (((-0.59405032, -0.22088673, 0.77350713), 60.0), ((0.17579642, 0.83399293, 0.52302143), 100.0))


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


def symmetric_alternatives(R: np.ndarray, ref: np.ndarray, vertical_only: bool = False) -> list[np.ndarray]:
    """(3, 3) rotations that turn a source already turned by R half a turn further, about each principal axis of
    ``ref`` (N, 3) (or only about +z, for gravity-aligned LiDAR): where symmetric scenes put a rival fit."""
    if vertical_only:
        axes = [np.array([0.0, 0.0, 1.0])]
    else:
        q = np.asarray(ref, dtype=np.float64)
        q = q - q.mean(axis=0)
        axes = list(np.linalg.eigh(q.T @ q)[1].T)
    return half_turns(R, axes)


def half_turns(R: np.ndarray, axes: Any) -> list[np.ndarray]:
    """(3, 3) rotations R followed by half a turn about each unit axis in ``axes`` (an iterable of (3,))."""
    return [Rotation.from_rotvec(np.pi * np.asarray(a)).as_matrix() @ R for a in axes]


def rival_rotations(R: np.ndarray, ref: np.ndarray, src: np.ndarray, vertical_only: bool = False) -> list[np.ndarray]:
    """Where to look for a rival of a success found with the source turned by R: its symmetric alternatives,
    then (SO(3)) the principal-axes alignments, which find the true fit of a scene whose twin the search
    reached first (a room corner looks the same turned 120° about its diagonal)."""
    alternatives = symmetric_alternatives(R, ref, vertical_only)
    return alternatives if vertical_only else alternatives + principal_axes_rotations(ref, src)


def yaw_hypotheses(step_degrees: float = 45.0) -> list[np.ndarray]:
    """(3, 3) rotations about +z by multiples of ``step_degrees`` (identity excluded), farthest first."""
    angles = np.arange(step_degrees, 360.0 - 1e-9, step_degrees)
    return _farthest_first([Rotation.from_euler("z", a, degrees=True).as_matrix() for a in angles])


def resample_rotations() -> list[np.ndarray]:
    """(3, 3) rotations of ``RESAMPLE_TURNS``, in order."""
    return [Rotation.from_rotvec(np.asarray(axis) / np.linalg.norm(axis) * np.radians(degrees)).as_matrix()
            for axis, degrees in RESAMPLE_TURNS]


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


@dataclass
class _Deferred:
    """A follow-up queued among the seeds (``SearchPlan.defer_followup``), at its chain ``depth``."""

    rotation: np.ndarray
    depth: int


def _rotation(item: np.ndarray | _Deferred) -> np.ndarray:
    return item.rotation if isinstance(item, _Deferred) else item


class SearchPlan:
    """Which source rotation to register next: the follow-up of the last pass, else the next seed.

    ``next()`` returns a (3, 3) rotation (the source is turned by it about its centroid) or None when the plan is
    spent, and sets ``role`` to ``"follow-up"``, ``"seed"`` or ``"rival"``; ``follow(R)`` reports the rotation
    estimated by the pass just run (None if it failed). A rotation within ``revisit_degrees`` of one already
    tried is skipped, so chains that reach the same place stop there.
    """

    def __init__(self, seeds: list[np.ndarray], max_followups: int = 3, revisit_degrees: float = 8.0,
                 max_passes: int = MAX_PASSES):
        self._seeds = list(seeds)
        self._tried: list[np.ndarray] = [np.eye(3)]
        self._depth = 0
        self._followup: np.ndarray | None = None
        self.max_followups, self.revisit_degrees, self.max_passes = max_followups, revisit_degrees, max_passes
        self.role, self._seed_role = "first", "seed"

    def _new(self, R: np.ndarray) -> bool:
        tried = np.stack(self._tried)  # (K, 3, 3)
        return bool(np.min(relative_rotation_error(tried, np.broadcast_to(R, tried.shape))) >= self.revisit_degrees)

    def check_only(self, rotations: list[np.ndarray], max_followups: int | None = None) -> None:
        """Replace the remaining seeds by ``rotations``, the rivals of a success. They are followed up like seeds
        (or ``max_followups`` times): a rival pass far from the twin often reaches it only after a few follow-ups."""
        self._seeds, self._seed_role = list(rotations), "rival"
        if max_followups is not None:
            self.max_followups = max_followups

    def defer_followup(self, R: np.ndarray, after_seeds: int = 1) -> None:
        """Queue R, the estimate of the pass just run, as its follow-up, but only after the next ``after_seeds``
        seeds (and their own follow-ups): the same passes as ``follow(R)``, in another order."""
        if self._depth < self.max_followups:
            self._seeds.insert(after_seeds, _Deferred(R, self._depth + 1))

    def follow(self, estimated: np.ndarray | None) -> None:
        """Report the rotation estimated by the pass just run (None if it failed)."""
        if estimated is not None and self._depth < self.max_followups and self._new(estimated):
            self._followup = estimated

    def next(self) -> np.ndarray | None:
        if len(self._tried) >= self.max_passes:
            return None
        if self._followup is not None:
            R, self._followup = self._followup, None
            self._depth, self.role = self._depth + 1, "follow-up"
        else:
            while self._seeds and not self._new(_rotation(self._seeds[0])):
                self._seeds.pop(0)
            if not self._seeds:
                return None
            item = self._seeds.pop(0)
            if isinstance(item, _Deferred):
                R, self._depth, self.role = item.rotation, item.depth, "follow-up"
            else:
                R, self._depth, self.role = item, 0, self._seed_role
        self._tried.append(R)
        return R
