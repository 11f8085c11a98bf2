"""How far a registration can be trusted: ``confidence`` (0-1), ``success`` and a ``failure_reason``.

The criterion looks only at the estimate and the two clouds (never at ground truth):

- ``inlier_ratio``: share of the model's correspondences within the acceptance radius under the estimate;
- ``num_inliers``: their number; ``inlier_cells``: how many cells of the coarsest grid they occupy (a wrong
  estimate's inliers come from the one or two patches that proposed it, a right one's from the whole overlap);
- ``overlap``: share of (a fixed subset of) the source points with a reference point within ``distance``
  (Open3D's fitness);
- ``constraint``: how well the overlapping geometry pins down all six degrees of freedom: the smallest
  eigenvalue over the largest of the point-to-plane Gauss-Newton matrix ``Σ J Jᵀ``, ``J = [(q - c)/L × n, n]``
  over the overlapping pairs (normals from the reference). A plane, a line, a cylinder or a sphere leaves some
  motion unconstrained and gives ~0, whatever the other numbers say.

A cloud that constrains nothing on its own (``Assessor.degenerate``: its constraint against itself below
``DEGENERATE_CLOUD``) makes every estimate a failure, so a rotation search is not even tried.

``confidence`` is the weakest of smooth steps over these (:data:`CRITERIA`, each 0.5 at its threshold), so
``success`` (``confidence >= 0.5``) needs every one to hold and a degenerate pair is never a confident answer.
The thresholds were chosen on synthetic positives and negatives only (``benchmarks/calibrate_confidence.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from ..geometry import apply_transform
from .metrics import correspondence_inliers

# Each criterion is a smooth step that is 0.5 at its threshold: ``(feature, threshold, width, log_scale)``.
# ``confidence`` is the weakest step, so ``success`` (confidence >= 0.5) needs every criterion to pass. Chosen on
# synthetic positives and negatives only (benchmarks/calibrate_confidence.py prints how they separate).
CRITERIA = {
    "constraint": ("constraint", 0.02, 0.3, True),  # planes, lines, spheres, corridors: ~0.002-0.008
    "agreement": ("inlier_cells", 40.0, 0.25, True),  # agreeing correspondences spread over >= 40 coarse cells
    "inliers": ("inlier_ratio", 0.05, 0.3, True),
    "overlap": ("overlap", 0.25, 0.05, False),
}
# A wrong estimate can still reach 40 cells where a room corner fits a box corner; then the overlap must be large.
STRONG = {"inlier_cells": (70.0, 0.25, True), "overlap": (0.45, 0.05, False)}
GATES = {"num_inliers": 10, "constraint": 0.02, "overlap": 0.05}
# A cloud whose own constraint is below this (planes 0.001, rods 0.0001-0.0003, spheres 0.002, flat ground 0 among the
# synthetic negatives; synthetic rooms and streets 0.028 and more) cannot be registered under any rotation.
DEGENERATE_CLOUD = 0.005
MAX_CHECK_POINTS = 4096  # source points used for the overlap and constraint features
NORMAL_NEIGHBORS = 12


@dataclass
class Assessment:
    """The verdict on one estimate: ``features`` by name, ``confidence`` in [0, 1], ``success`` and, when it
    failed, the first reason in plain words."""

    confidence: float
    success: bool
    failure_reason: str
    features: dict[str, float] = field(default_factory=dict)


class Assessor:
    """Scores estimates of one (ref, src) pair; the reference's KD-tree and normals are built once and shared by
    every hypothesis of a rotation search.

    Args:
        ref_points (N, 3), src_points (M, 3): the clouds the model saw (metres).
        distance: the overlap radius (m); acceptance_radius: the correspondence inlier radius (m).
    """

    def __init__(self, ref_points: np.ndarray, src_points: np.ndarray, distance: float, acceptance_radius: float,
                 cell: float, seed: int = 0):
        self.ref = np.asarray(ref_points, dtype=np.float64)
        src = np.asarray(src_points, dtype=np.float64)
        if len(src) > MAX_CHECK_POINTS:
            src = src[np.random.default_rng(seed).choice(len(src), MAX_CHECK_POINTS, replace=False)]
        self.src = src
        self.distance = float(distance)
        self.acceptance_radius = float(acceptance_radius)
        self.cell = float(cell)
        self.tree = cKDTree(self.ref)
        self.seed = seed
        self._normals: dict[int, np.ndarray] = {}
        self._cloud_constraints: tuple[float, float] | None = None

    def features(self, transform: np.ndarray, ref_corr: np.ndarray, src_corr: np.ndarray) -> dict[str, float]:
        """The criterion's inputs for ``transform`` (4, 4) src → ref and the (C, 3) correspondences."""
        inliers, ratio, cells = 0, 0.0, 0
        if len(ref_corr):
            good = correspondence_inliers(ref_corr, src_corr, transform, self.acceptance_radius)
            inliers, ratio = int(np.count_nonzero(good)), float(good.mean())
            cells = len(np.unique(np.floor(ref_corr[good] / self.cell).astype(np.int64), axis=0))
        moved = apply_transform(self.src, transform)
        dist, idx = self.tree.query(moved, k=1, distance_upper_bound=self.distance)
        hit = np.isfinite(dist)
        return {"inlier_ratio": ratio, "num_inliers": float(inliers), "inlier_cells": float(cells),
                "overlap": float(hit.mean()), "constraint": self._constraint(idx[hit])}

    def assess(self, transform: np.ndarray, ref_corr: np.ndarray, src_corr: np.ndarray,
               failed: str = "") -> Assessment:
        if failed or not np.all(np.isfinite(transform)):
            return Assessment(0.0, False, failed or "non-finite transform")
        f = self.features(transform, ref_corr, src_corr)
        conf = confidence_from_features(f)
        reason = failure_reason(f, conf)
        return Assessment(conf, not reason, reason, f)

    def _constraint(self, ref_idx: np.ndarray) -> float:
        """Smallest / largest eigenvalue of the point-to-plane information matrix over the matched ref points."""
        ref_idx = np.unique(ref_idx)
        if len(ref_idx) < 6:
            return 0.0
        return information_ratio(self.ref[ref_idx], self._normals_of(ref_idx))

    def degenerate(self, verdict: Assessment) -> Assessment | None:
        """``verdict`` as a failure when the reference or the source on its own leaves a motion unconstrained
        (its constraint against itself, :meth:`cloud_constraints`, below ``DEGENERATE_CLOUD``): then no estimate
        can be trusted, under any rotation, and a rotation search is pointless. None when both clouds are fine."""
        for name, value in zip(("reference", "source"), self.cloud_constraints()):
            if value < DEGENERATE_CLOUD:
                reason = (f"the {name} cloud on its own leaves a motion unconstrained (a plane, a line or a "
                          f"sphere-like shape; its constraint {value:.4f}), so no estimate can be trusted")
                features = {**verdict.features, f"{name}_constraint": value}
                return Assessment(0.0 if verdict.success else verdict.confidence, False, reason, features)
        return None

    def cloud_constraints(self) -> tuple[float, float]:
        """The constraint of each cloud against itself (the reference on at most ``MAX_CHECK_POINTS`` of its
        points, the source on its checked subset), computed once."""
        if self._cloud_constraints is None:
            idx = np.arange(len(self.ref))
            if len(idx) > MAX_CHECK_POINTS:
                idx = np.random.default_rng(self.seed).choice(len(idx), MAX_CHECK_POINTS, replace=False)
            ref = self._constraint(idx)
            src = information_ratio(self.src, estimate_normals(self.src, cKDTree(self.src))) if len(self.src) >= 6 \
                else 0.0
            self._cloud_constraints = (ref, src)
        return self._cloud_constraints

    def _normals_of(self, ref_idx: np.ndarray) -> np.ndarray:
        missing = np.array([int(i) for i in ref_idx if int(i) not in self._normals], dtype=np.int64)
        if len(missing):
            for i, normal in zip(missing, estimate_normals(self.ref[missing], self.tree, self.ref)):
                self._normals[int(i)] = normal
        return np.stack([self._normals[int(i)] for i in ref_idx])


def information_ratio(q: np.ndarray, n: np.ndarray) -> float:
    """Smallest over largest eigenvalue of the point-to-plane Gauss-Newton matrix ``Σ J Jᵀ / K``,
    ``J = [(q - c)/L × n, n]``, of (K, 3) points q with unit normals n (0 when it vanishes)."""
    c = q.mean(axis=0)
    length = np.sqrt(np.mean(np.sum((q - c) ** 2, axis=1))) or 1.0
    J = np.concatenate([np.cross((q - c) / length, n), n], axis=1)  # (K, 6)
    eig = np.linalg.eigvalsh(J.T @ J / len(J))  # ascending
    return float(max(eig[0], 0.0) / eig[-1]) if eig[-1] > 0 else 0.0


def estimate_normals(queries: np.ndarray, tree: cKDTree, cloud: np.ndarray | None = None) -> np.ndarray:
    """(K, 3) unit normals at ``queries`` from the covariance of their ``NORMAL_NEIGHBORS`` nearest points of
    ``cloud`` (the tree's points; default ``queries``), smallest eigenvector."""
    cloud = queries if cloud is None else cloud
    k = min(NORMAL_NEIGHBORS, len(cloud))
    _, nbr = tree.query(queries, k=k)
    nb = cloud[nbr.reshape(len(queries), k)]  # (K, k, 3)
    nb = nb - nb.mean(axis=1, keepdims=True)
    return np.linalg.eigh(np.einsum("kni,knj->kij", nb, nb))[1][:, :, 0]  # (K, 3): ascending eigenvalues


def _step(x: float, threshold: float, width: float, log_scale: bool) -> float:
    z = np.log(max(x, 1e-12) / threshold) / width if log_scale else (x - threshold) / width
    return float(1.0 / (1.0 + np.exp(-np.clip(z, -50, 50))))


def criterion_scores(f: dict[str, float]) -> dict[str, float]:
    """Each criterion's smooth step in [0, 1] (0.5 at its threshold)."""
    scores = {name: _step(f[key], thr, w, log) for name, (key, thr, w, log) in CRITERIA.items()}
    scores["strong"] = max(_step(f[key], thr, w, log) for key, (thr, w, log) in STRONG.items())
    return scores


def confidence_from_features(f: dict[str, float]) -> float:
    """The weakest criterion's step, in [0, 1]."""
    return min(criterion_scores(f).values())


REASONS = {
    "constraint": "the overlapping geometry does not constrain every degree of freedom (a plane, a line or a "
                  "sphere-like shape; constraint {constraint:.3f})",
    "agreement": "the correspondences that agree with the estimate come from a small region "
                 "({inlier_cells:.0f} coarse cells)",
    "inliers": "only {inlier_ratio:.1%} of the correspondences agree with the estimate",
    "overlap": "the aligned clouds barely overlap ({overlap:.1%} of the source points)",
    "strong": "the support is neither wide ({inlier_cells:.0f} coarse cells) nor the overlap large "
              "({overlap:.1%})",
}


def failure_reason(f: dict[str, float], confidence: float) -> str:
    """Empty when every criterion passes, else the weakest one in words."""
    if f["num_inliers"] < GATES["num_inliers"]:
        return f"only {int(f['num_inliers'])} correspondences agree with the estimate"
    scores = criterion_scores(f)
    weakest = min(scores, key=scores.get)
    return "" if scores[weakest] >= 0.5 else REASONS[weakest].format(**f)


# A result picked among many rotated hypotheses needs more evidence than a single pass. Over the 1612 passes of
# 36 searches on synthetic negatives (seed 5, not the benchmark's; first passes at most 0.34) the best wrong fits
# reached 0.55 (a room half folded onto the other half) and 0.58 (a room against a box); 24 of the 29 right
# passes of 16 held-out synthetic positives (seed 9200) were above 0.69. With plane-frame seeds
# (:mod:`.manhattan`), 17 searches on the same negatives reached 0.62 (unrelated box-like rooms): the margin is thin.
SEARCH_BAR = 0.65


def found_by_search(verdict: Assessment) -> Assessment:
    """``verdict`` of a rotation-search pass on the single-pass scale: confidence mapped piecewise linearly so
    that ``SEARCH_BAR`` becomes 0.5 (0 and 1 stay), so ``success`` (confidence >= 0.5) needs ``SEARCH_BAR``."""
    c = verdict.confidence
    confidence = 0.5 * c / SEARCH_BAR if c < SEARCH_BAR else 0.5 + 0.5 * (c - SEARCH_BAR) / (1.0 - SEARCH_BAR)
    return _lowered(verdict, confidence, f"found among rotated hypotheses with confidence {c:.2f}, short of the "
                    f"{SEARCH_BAR} a search result needs", verdict.features)


def _lowered(verdict: Assessment, confidence: float, reason: str, features: dict[str, float]) -> Assessment:
    """``verdict`` with a lower ``confidence``; a success it ends fails with ``reason``, a failure keeps its own."""
    success = verdict.success and confidence >= 0.5
    lost = verdict.success and not success
    return Assessment(confidence, success, reason if lost else verdict.failure_reason, features)


# A rival closer than this to the answer is the same solution, not a competitor.
RIVAL_MIN_DEGREES = 15.0
RIVAL_MARGIN = 0.15


def with_rivals(verdict: Assessment, margin_over_rival: float, rival_degrees: float,
                compared: tuple[float, float] | None = None) -> Assessment:
    """``verdict`` with its confidence capped at ``0.5 + margin_over_rival - RIVAL_MARGIN``: an answer whose best
    distinct rival (``rival_degrees`` away) is within ``RIVAL_MARGIN`` of its confidence is not a success.

    ``compared``: the (rival, answer) confidences the margin was taken between, when they are not
    ``verdict.confidence`` and the rival's on its scale (the search compares passes before ``found_by_search``)."""
    cap = 0.5 + margin_over_rival - RIVAL_MARGIN
    if cap >= verdict.confidence:
        return verdict
    rival, answer = compared or (verdict.confidence - margin_over_rival, verdict.confidence)
    reason = (f"ambiguous: an estimate {rival_degrees:.0f}° away fits almost as well (confidence "
              f"{rival:.2f} against {answer:.2f}), as in a symmetric scene")
    return _lowered(verdict, max(0.0, cap), reason, {**verdict.features, "rival_margin": margin_over_rival})
