"""Local refinement of a rigid transform: point-to-plane ICP or GICP from an initial estimate.

Directions follow the package: every transform is ``T_ref_src`` (``ref ≈ R @ src + t``). small_gicp names the
same matrix ``T_target_source`` with the arguments in ``(target, source)`` order, so
``small_gicp.align(ref, src, T_ref_src)`` is what :func:`refine` calls.

Backends: ``small_gicp`` (optional, C++, ``pip install small_gicp``) when it is importable, else a NumPy/SciPy
Gauss-Newton loop with the same cost (``backend="numpy"`` forces it). Two stages, coarse to fine: first within
``coarse × d`` on a ``2 × voxel_size`` grid, then within ``d = max_correspondence_distance`` on the
``voxel_size`` grid (normals / covariances from the 20 nearest neighbours). Each stage pairs each src point with
its nearest ref point within its distance and stops after ``max_iterations`` or when the update is below
``1e-4`` rad / ``1e-4`` of its distance. The coarse stage widens the basin: on the 3DMatch mini pairs it brings
two pairs at 0.10-0.22 m mean displacement to 3-7 cm, where a single stage at ``d`` stays put
(``benchmarks/bench_refine.py``).

* ``"icp"``: point-to-plane ICP (residual along the ref normal).
* ``"gicp"``: generalized ICP (plane-to-plane, Segal et al. 2009).

:func:`refine` then scores the initial and the refined transform with Open3D's ``evaluate_registration`` on the
clouds as given and keeps the refined one only if it is not worse (see :func:`is_not_worse`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from ..data.grid import bounds
from ..data.neighbors import kd_tree
from ..errors import ConfigError
from ..geometry import apply_transform
from .metrics import evaluate_registration

REFINE_METHODS = ("icp", "gicp")
BACKENDS = ("auto", "small_gicp", "numpy")
NEIGHBOURS = 20  # for normals / covariances, as small_gicp's default
_GICP_EPS = 1e-3  # plane covariance eigenvalues (1, 1, eps), as GICP
COARSE = 4.0  # the coarse stage's distance, in units of max_correspondence_distance


@dataclass
class Refinement:
    """What :func:`refine` did.

    Attributes:
        transform: (4, 4) float64 ``T_ref_src``: the refined transform if ``accepted``, else the initial one.
        refined_transform: (4, 4) what the optimiser returned (whether kept or not).
        accepted: the refined transform was kept.
        method / backend: ``icp`` / ``gicp``; ``small_gicp`` / ``numpy``.
        iterations: optimiser iterations.
        fitness_before / rmse_before / fitness_after / rmse_after: Open3D ``evaluate_registration`` at
            ``max_correspondence_distance`` on the input clouds, for the initial and the refined transform.
        seconds: wall time of the whole refinement including both evaluations.
        message: empty when accepted, else why the initial transform was kept.
        correspondence_set: (K, 2) int64 ``(src_index, ref_index)`` pairs of ``transform`` at that distance
            (those of :func:`~.metrics.evaluate_registration`, so a caller need not query them again).
    """

    transform: np.ndarray
    refined_transform: np.ndarray
    accepted: bool
    method: str
    backend: str
    iterations: int
    fitness_before: float
    rmse_before: float
    fitness_after: float
    rmse_after: float
    seconds: float
    message: str = ""
    correspondence_set: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64), repr=False)

    def to_dict(self) -> dict:
        return {"method": self.method, "backend": self.backend, "accepted": self.accepted,
                "iterations": self.iterations, "fitness_before": self.fitness_before,
                "inlier_rmse_before": self.rmse_before, "fitness_after": self.fitness_after,
                "inlier_rmse_after": self.rmse_after if np.isfinite(self.rmse_after) else None,  # JSON-safe
                "seconds": self.seconds, "message": self.message}


def have_small_gicp() -> bool:
    try:
        import small_gicp  # noqa: F401
    except ImportError:
        return False
    return True


def is_not_worse(fitness_before: float, rmse_before: float, fitness_after: float, rmse_after: float) -> bool:
    """The refined fit is kept when it pairs at least as many src points within the distance (fitness) and,
    unless it pairs more, its inlier RMSE is not higher."""
    if fitness_after != fitness_before:
        return fitness_after > fitness_before
    return rmse_after <= rmse_before


def refine(src: np.ndarray, ref: np.ndarray, T_init: np.ndarray, max_correspondence_distance: float,
           method: str = "gicp", voxel_size: float | None = None, max_iterations: int = 30,
           backend: str = "auto", ref_tree: cKDTree | None = None, coarse: float | None = COARSE) -> Refinement:
    """Refine ``T_init`` (src -> ref) locally.

    Args:
        src (M, 3), ref (N, 3): the clouds as given (float64).
        T_init: (4, 4) initial ``T_ref_src``.
        max_correspondence_distance: pairs farther apart are ignored, in the optimiser and in the scores.
        method: ``"icp"`` (point-to-plane) or ``"gicp"``.
        voxel_size: grid the optimiser runs on; None or 0: the clouds as given.
        backend: ``"auto"`` (small_gicp when installed, else NumPy), ``"small_gicp"`` or ``"numpy"``.
        ref_tree: a cKDTree of ``ref`` to reuse for the scores.
        coarse: the first stage's distance in units of ``max_correspondence_distance``; None or 0: one stage.
    """
    if method not in REFINE_METHODS:
        raise ConfigError(f"unknown refinement '{method}' (use {', '.join(REFINE_METHODS)} or None)")
    if backend not in BACKENDS:
        raise ConfigError(f"unknown refinement backend '{backend}' (use {', '.join(BACKENDS)})")
    if not max_correspondence_distance > 0:
        raise ConfigError(f"max_correspondence_distance must be > 0, got {max_correspondence_distance}")
    if backend == "auto":
        backend = "small_gicp" if have_small_gicp() else "numpy"
    start = time.perf_counter()
    src, ref = np.asarray(src, dtype=np.float64), np.asarray(ref, dtype=np.float64)
    T_init = np.asarray(T_init, dtype=np.float64)
    d = float(max_correspondence_distance)
    tree = ref_tree if ref_tree is not None else kd_tree(ref)
    fit0, rmse0, pairs0 = evaluate_registration(src, ref, d, T_init, ref_tree=tree)
    stages = [(coarse * d, 2 * voxel_size if voxel_size else None)] if coarse else []
    T, iterations = T_init.copy(), 0
    for dist, grid in stages + [(d, voxel_size)]:
        src_g, ref_g = _grid(src, grid), _grid(ref, grid)
        if len(src_g) < NEIGHBOURS or len(ref_g) < NEIGHBOURS or not np.all(np.isfinite(T)):
            continue
        step = _small_gicp if backend == "small_gicp" else _numpy_refine
        T, n = step(src_g, ref_g, T, dist, method, max_iterations)
        iterations += n
    if np.all(np.isfinite(T)):
        fit1, rmse1, pairs1 = evaluate_registration(src, ref, d, T, ref_tree=tree)
    else:
        fit1, rmse1, pairs1 = 0.0, float("inf"), pairs0[:0]
    accepted = bool(np.all(np.isfinite(T)) and is_not_worse(fit0, rmse0, fit1, rmse1))
    message = "" if accepted else (
        f"{method} refinement kept out: fitness {fit1:.4f} / rmse {rmse1:.4g} at {d:g} after it against "
        f"{fit0:.4f} / {rmse0:.4g} before; the unrefined transform is returned")
    return Refinement(transform=T if accepted else T_init.copy(), refined_transform=T, accepted=accepted,
                      method=method, backend=backend, iterations=iterations, fitness_before=fit0,
                      rmse_before=rmse0, fitness_after=fit1, rmse_after=rmse1,
                      seconds=time.perf_counter() - start, message=message,
                      correspondence_set=pairs1 if accepted else pairs0)


def _grid(points: np.ndarray, voxel_size: float | None) -> np.ndarray:
    """(N, 3) -> (N', 3) one point (the centroid) per occupied voxel; the input when voxel_size is falsy."""
    if not voxel_size:
        return points
    keys = np.floor((points - bounds(points)[0]) / voxel_size).astype(np.int64)
    dims = bounds(keys)[1] + 1
    # One int64 per voxel, in the same lexicographic order as the rows (np.unique(axis=0) sorts 10x slower).
    packed = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    _, inverse, counts = np.unique(packed, return_inverse=True, return_counts=True)
    sums = np.stack([np.bincount(inverse, weights=points[:, i], minlength=len(counts)) for i in range(3)], axis=1)
    return sums / counts[:, None]


def _small_gicp(src: np.ndarray, ref: np.ndarray, T_init: np.ndarray, d: float, method: str,
                max_iterations: int) -> tuple[np.ndarray, int]:
    import small_gicp

    target, source = small_gicp.PointCloud(ref), small_gicp.PointCloud(src)
    tree = small_gicp.KdTree(target)
    small_gicp.estimate_normals_covariances(target, tree, NEIGHBOURS)
    small_gicp.estimate_normals_covariances(source, small_gicp.KdTree(source), NEIGHBOURS)
    kind = "GICP" if method == "gicp" else "PLANE_ICP"
    out = small_gicp.align(target, source, tree, init_T_target_source=T_init, registration_type=kind,
                           max_correspondence_distance=d, max_iterations=max_iterations,
                           rotation_epsilon=1e-4, translation_epsilon=1e-4 * d)
    return np.asarray(out.T_target_source, dtype=np.float64), int(out.iterations)


def _local_frames(points: np.ndarray, tree: cKDTree) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) normals and (N, 3, 3) plane covariances ``V diag(1, 1, eps) V^T`` from the nearest neighbours."""
    k = min(NEIGHBOURS, len(points))
    _, idx = tree.query(points, k=k)
    nb = points[idx] - points[idx].mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", nb, nb) / k
    _, vecs = np.linalg.eigh(cov)  # ascending eigenvalues: column 0 is the normal
    plane = vecs @ (np.array([_GICP_EPS, 1.0, 1.0])[:, None] * np.swapaxes(vecs, 1, 2))
    return vecs[:, :, 0], plane


def _skew(v: np.ndarray) -> np.ndarray:
    """(N, 3) -> (N, 3, 3) cross-product matrices."""
    z = np.zeros(len(v))
    return np.stack([np.stack([z, -v[:, 2], v[:, 1]], 1), np.stack([v[:, 2], z, -v[:, 0]], 1),
                     np.stack([-v[:, 1], v[:, 0], z], 1)], 1)


def _exp_se3(xi: np.ndarray) -> np.ndarray:
    """(6,) (rotation vector, translation) -> (4, 4)."""
    from scipy.spatial.transform import Rotation

    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(xi[:3]).as_matrix()
    out[:3, 3] = xi[3:]
    return out


def _numpy_refine(src: np.ndarray, ref: np.ndarray, T_init: np.ndarray, d: float, method: str,
                  max_iterations: int) -> tuple[np.ndarray, int]:
    """Gauss-Newton on ``Σ e_i^T Ω_i e_i`` with ``e_i = T src_i - ref_j``; ``Ω = n n^T`` (point-to-plane) or
    ``(C_ref + R C_src R^T)^-1`` (GICP); the update is left-multiplied: ``T <- exp(ξ) T``."""
    tree = cKDTree(ref)
    normals, ref_cov = _local_frames(ref, tree)
    src_cov = _local_frames(src, cKDTree(src))[1] if method == "gicp" else None
    T = T_init.copy()
    iterations = 0
    for iterations in range(1, max_iterations + 1):
        moved = apply_transform(src, T)
        dist, j = tree.query(moved, k=1, distance_upper_bound=d)
        hit = np.isfinite(dist)
        if hit.sum() < 6:
            break
        p, e = moved[hit], moved[hit] - ref[j[hit]]
        if method == "icp":
            n = normals[j[hit]]
            omega = n[:, :, None] * n[:, None, :]
        else:
            R = T[:3, :3]
            omega = np.linalg.inv(ref_cov[j[hit]] + R @ src_cov[hit] @ R.T)
        jac = np.concatenate([-_skew(p), np.broadcast_to(np.eye(3), (len(p), 3, 3))], axis=2)  # (K, 3, 6)
        oj = omega @ jac
        H = np.einsum("kai,kaj->ij", jac, oj)
        g = np.einsum("kai,ka->i", oj, e)
        try:
            xi = -np.linalg.solve(H + 1e-9 * np.eye(6) * np.trace(H), g)
        except np.linalg.LinAlgError:
            break
        T = _exp_se3(xi) @ T
        if np.linalg.norm(xi[:3]) < 1e-4 and np.linalg.norm(xi[3:]) < 1e-4 * d:
            break
    return T, iterations
