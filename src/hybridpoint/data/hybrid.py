"""Hybrid point sampler (paper §2.2, ARCHITECTURE.md §2): salient ISS points, non-salient grid points, hybrid nodes.

Salient points come from a weighted ISS detector with greedy NMS on the second-to-last pyramid level; the
non-salient points are the last-level grid points farther than ``sigma`` from every salient point; the hybrid
nodes are ``[salient; non-salient]``. Everything reproduces the reference bit for bit (ARCHITECTURE.md §10, "ISS
round-off hazard"): on KITTI-like data many candidates have one or two neighbours, so their λ3 is pure float
round-off and still decides the NMS order. That is why the covariance is built in the reference's exact
arithmetic (float32 products, float64 accumulation in neighbour order, numpy's float32 ``np.sum``).
"""

from __future__ import annotations

import itertools
import warnings

import numpy as np
import torch
from scipy.spatial import cKDTree

from ..config import SamplerConfig
from ..errors import ConfigError, PointCloudError
from ..geometry import pairwise_sq_distance

_NODE_MODES = ("hybrid", "superpoint", "salient", "nonsalient")

__all__ = ["iss_salient_points", "iss_eigenvalues", "nearest_salient_distance", "nonsalient_points", "sample_nodes"]


def _as_points(points: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise PointCloudError(f"{name} must have shape (N, 3), got {arr.shape}")
    arr = np.ascontiguousarray(arr, dtype=np.float32)
    if not np.isfinite(arr).all():
        raise PointCloudError(f"{name} contains NaN or Inf coordinates")
    return arr


# The reference's KD-tree leaf sizes. The ball query can accept a whole tree node without per-point distance
# tests, so only the same tree guarantees the same neighbour set for points exactly at the radius.
_ISS_LEAFSIZE = 32
_NMS_LEAFSIZE = 10
_DIST_CHUNK = 1 << 22  # elements of one grid-to-salient distance block


def _ball_neighbours(points: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Padded radius neighbours, the point itself excluded: ``(indices (N, K) int64, counts (N,) int64)``.

    scipy ball query semantics (distance <= radius, float64 on the float32 coordinates), indices ascending per
    row; padding slots hold the row's own index so that they contribute an exact zero difference vector.
    Duplicates of the point (distance 0) stay neighbours: only the index itself is dropped.
    """
    n = len(points)
    lists = cKDTree(points, leafsize=_ISS_LEAFSIZE).query_ball_point(points, radius, return_sorted=True)
    counts = np.fromiter(map(len, lists), dtype=np.int64, count=n)
    flat = np.fromiter(itertools.chain.from_iterable(lists), dtype=np.int64, count=int(counts.sum()))
    rows = np.repeat(np.arange(n), counts)
    keep = flat != rows
    flat, rows = flat[keep], rows[keep]
    counts = np.bincount(rows, minlength=n).astype(np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    cols = np.arange(len(flat)) - starts[rows]
    width = int(counts.max()) if n else 0
    indices = np.repeat(np.arange(n)[:, None], width, axis=1)
    indices[rows, cols] = flat
    return indices, counts


def iss_eigenvalues(points: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues of the reference's weighted ISS covariance of every point that has a neighbour.

    Args:
        points: (N, 3) float32.
        radius: neighbour radius (inclusive); the point itself is excluded.

    Returns:
        ``(lambdas (N', 3) float64, descending; rows (N',) int64)`` where ``rows`` are the points with at least
        one neighbour. ``C = sum_j w_j d_j d_j^T / sum_j w_j`` with ``d_j = p_j - p_i`` and ``w_j = 1/|d_j|``.
    """
    points = _as_points(points, "ISS input")
    if len(points) == 0:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    nbr, counts = _ball_neighbours(points, radius)
    rows = np.flatnonzero(counts > 0)
    if len(rows) == 0:
        return np.zeros((0, 3)), rows
    nbr, counts = nbr[rows], counts[rows]
    diff = points[nbr] - points[rows, None, :]  # (N', K, 3) float32, zero at padding
    dist = np.linalg.norm(diff, axis=-1)
    dist[dist == 0] = 0.001
    valid = np.arange(nbr.shape[1]) < counts[:, None]
    weights = np.where(valid, np.float32(1) / dist, np.float32(0))  # float32
    # Sequential float64 accumulation in neighbour order, vectorised over points (one column at a time);
    # padded slots add an exact 0.
    cov = np.zeros((len(rows), 3, 3))
    for j in range(nbr.shape[1]):
        d = diff[:, j]
        cov += weights[:, j, None, None] * (d[:, :, None] * d[:, None, :])
    # numpy's pairwise float32 sum depends on the length, so sum each neighbour-count group separately.
    wsum = np.empty(len(rows), dtype=np.float32)
    for n in np.unique(counts):
        group = counts == n
        wsum[group] = np.sum(weights[group, :n], axis=1)
    cov /= wsum[:, None, None]
    return np.linalg.svd(cov, compute_uv=False), rows


def _nms(candidates: np.ndarray, scores: np.ndarray, radius: float, max_num: int) -> np.ndarray:
    """Greedy NMS: indices into ``candidates`` in pick order (largest score first, ties by input order)."""
    order = np.argsort(-scores, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    # Tree over the candidates in input order, as the reference; the lists include the point itself.
    suppress = cKDTree(candidates, leafsize=_NMS_LEAFSIZE).query_ball_point(candidates, radius)
    alive = np.ones(len(order), dtype=bool)  # indexed by rank
    picks: list[int] = []
    start = 0
    while len(picks) < max_num:
        start += int(np.argmax(alive[start:]))
        if not alive[start]:
            break
        picks.append(order[start])
        alive[rank[suppress[order[start]]]] = False
    return np.asarray(picks, dtype=np.int64)


def iss_salient_points(
    points: np.ndarray,
    radius: float,
    nms_radius: float,
    gamma21: float = 0.6,
    gamma32: float = 0.6,
    max_num: int = 5000,
    return_candidates: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Salient points of one cloud: weighted ISS + greedy NMS, as the reference.

    Args:
        points: (N, 3) float32 (the ISS pyramid level of one cloud).
        radius: ISS neighbour radius; nms_radius: suppression radius (both inclusive).
        gamma21, gamma32: candidate if ``λ2/(λ1+1e-6) < gamma21`` and ``λ3/(λ2+1e-6) < gamma32``.
        max_num: at most this many salient points.
        return_candidates: also return the candidates (input order) and their λ3.

    Returns:
        salient (K, 3) float32 in NMS pick order (K may be 0: the reference raises there, we do not);
        with ``return_candidates``: ``(salient, candidates (C, 3) float32, lambda3 (C,) float64)``.
    """
    points = _as_points(points, "ISS input")
    lambdas, rows = iss_eigenvalues(points, radius)
    l1, l2, l3 = lambdas.T
    is_candidate = (l2 / (l1 + 1e-6) < gamma21) & (l3 / (l2 + 1e-6) < gamma32)
    candidates, scores = points[rows[is_candidate]], l3[is_candidate]
    if len(candidates):
        salient = candidates[_nms(candidates, scores, nms_radius, max_num)]
    else:
        salient = np.zeros((0, 3), dtype=np.float32)
    return (salient, candidates, scores) if return_candidates else salient


def nearest_salient_distance(grid_points: np.ndarray, salient: np.ndarray) -> np.ndarray:
    """(M,) float32 distance of each grid point to its nearest salient point (+inf when there is none).

    As the reference (GeoTransformer's ``pairwise_distance``): ``sqrt(min(clamp(|x|² − 2x·y + |y|², 0)))`` in
    float32. The expanded form loses precision for nearly coincident points (≈1e-3 m at distance 0), but the
    ``> sigma`` test only needs it near sigma, where it is accurate to ~1e-7 relative. The squared distances
    are computed in NumPy (same bits as torch here, without torch's thread start-up on tiny matrices); the
    final sqrt is torch's, whose float32 sqrt is not always correctly rounded (1 ulp off NumPy's on the
    parity data).
    """
    grid_points, salient = _as_points(grid_points, "grid points"), _as_points(salient, "salient points")
    if len(salient) == 0 or len(grid_points) == 0:
        return np.full(len(grid_points), np.inf, dtype=np.float32)
    step = max(1, _DIST_CHUNK // len(salient))  # bounds the (rows, K) block in memory
    nearest_sq = np.concatenate([
        pairwise_sq_distance(grid_points[i : i + step], salient).min(axis=1) for i in range(0, len(grid_points), step)
    ])
    return torch.sqrt(torch.from_numpy(nearest_sq)).numpy()


def nonsalient_points(
    grid_points: np.ndarray, salient: np.ndarray, sigma: float
) -> tuple[np.ndarray, np.ndarray]:
    """Grid points whose nearest salient point is farther than ``sigma`` (strict), in grid order.

    Args:
        grid_points: (M, 3) float32 last-level grid points of one cloud; salient: (K, 3) float32 (K may be 0).

    Returns:
        ``(points (k, 3) float32, mask (M,) bool)``.
    """
    grid_points = _as_points(grid_points, "grid points")
    mask = nearest_salient_distance(grid_points, salient) > np.float32(sigma)
    return grid_points[mask], mask


def sample_nodes(
    iss_points: np.ndarray, grid_points: np.ndarray, cfg: SamplerConfig
) -> tuple[np.ndarray, int]:
    """The coarse nodes of one cloud, by ``cfg.node_mode``.

    Args:
        iss_points: (N2, 3) float32, pyramid level ``num_stages - 2`` (ISS input).
        grid_points: (N3, 3) float32, the last grid level (superpoints).
        cfg: sampler config (radii, thresholds, ``node_mode``).

    Returns:
        ``(nodes (M, 3) float32, num_salient)``; the first ``num_salient`` nodes are salient.
        hybrid: ``[salient; non-salient]``; superpoint: the grid points, 0; salient: salient only, M;
        nonsalient: the non-salient grid points only, 0.

    Raises:
        PointCloudError: the selected node set is empty (or salient mode finds no salient point).
    """
    mode = cfg.node_mode
    if mode not in _NODE_MODES:
        raise ConfigError(f"unknown node_mode '{mode}' (choose from: {', '.join(_NODE_MODES)})")
    grid_points = _as_points(grid_points, "grid points")
    if mode == "superpoint":
        nodes, num_salient = grid_points, 0
    else:
        salient = iss_salient_points(
            iss_points, cfg.iss_radius, cfg.nms_radius, cfg.gamma21, cfg.gamma32, cfg.max_num
        )
        if mode == "salient":
            if len(salient) == 0:
                raise PointCloudError("node_mode 'salient': the cloud has no salient (ISS) point")
            nodes, num_salient = salient, len(salient)
        else:
            nonsalient, _ = nonsalient_points(grid_points, salient, cfg.sigma_nonsalient)
            if mode == "nonsalient":
                nodes, num_salient = nonsalient, 0
            else:
                if len(salient) == 0:
                    warnings.warn("cloud has no salient (ISS) point; using the non-salient nodes alone", stacklevel=2)
                nodes, num_salient = np.concatenate([salient, nonsalient]), len(salient)
    if len(nodes) == 0:
        raise PointCloudError(f"node_mode '{mode}' gives no node for this cloud")
    return nodes, num_salient


def cloud_nodes(points: np.ndarray, config) -> tuple[np.ndarray, int, int]:
    """The nodes one cloud gets in the pipeline (grid pyramid, then the configured node sampler).

    Args:
        points: (N, 3) float32 level-0 points.
        config: a :class:`hybridpoint.config.Config`.
    Returns:
        nodes (M, 3) float32 (salient first), number of salient nodes, number of last-level grid superpoints.
    """
    from .grid import grid_subsample

    levels = [np.ascontiguousarray(points, dtype=np.float32)]
    lengths = np.array([len(points)])
    for level in range(1, config.pyramid.num_stages):
        pts, lengths = grid_subsample(levels[-1], lengths, config.pyramid.voxel_size(level))
        levels.append(pts)
    nodes, num_salient = sample_nodes(levels[-2], levels[-1], config.sampler)
    return nodes, num_salient, len(levels[-1])
