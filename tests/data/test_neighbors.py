"""Radius neighbours against the reference vectors (parity README §4-5) and a brute-force float32 oracle.

Tolerance: none on sets. Only the rows where the truncation cuts a group of EQUAL float32 distances are
excluded (the reference's neighbour set there depends on nanoflann's traversal); we find them ourselves and
check that their number is the one the reference recorded in ``config.json:radius_search``.
"""

from __future__ import annotations

import numpy as np
import pytest

from hybridpoint.data import neighbors as nb
from hybridpoint.data.neighbors import down_up_neighbors, kd_tree, neighbor_sq_distances, radius_neighbors
from hybridpoint.errors import ConfigError, PointCloudError
from tests.conftest import UNITS_CASES
from tests.data.test_grid import is_alias, num_stages


def untruncated(queries, supports, q_len, s_len, radius, limit) -> tuple[int, np.ndarray]:
    """The untruncated width, and (Nq,) bool: rows with more than ``limit`` neighbours whose limit-th and
    (limit+1)-th float32 squared distances are equal (the truncation cuts a tie)."""
    full = radius_neighbors(queries, supports, q_len, s_len, radius, None)
    if full.shape[1] <= limit:
        return full.shape[1], np.zeros(len(queries), dtype=bool)
    dist = neighbor_sq_distances(queries, supports, full)
    return full.shape[1], np.isfinite(dist[:, limit]) & (dist[:, limit - 1] == dist[:, limit])


def check_rows(ours: np.ndarray, theirs: np.ndarray, queries, supports, radius, skip: np.ndarray) -> None:
    """Same width and padding value; rows equal as sets except ``skip``; ours sorted by float32 distance,
    within the radius, padded only at the row tail."""
    pad = len(supports)
    assert ours.shape == theirs.shape
    assert ours.max() <= pad and theirs.max() <= pad
    np.testing.assert_array_equal((ours < pad).sum(1), (theirs < pad).sum(1))
    differ = (np.sort(ours, axis=1) != np.sort(theirs, axis=1)).any(axis=1)
    assert not (differ & ~skip).any(), f"rows {np.flatnonzero(differ & ~skip)[:10]} differ"
    dist = neighbor_sq_distances(queries, supports, ours)
    filled = np.where(np.isfinite(dist), dist, np.finfo(np.float32).max)  # padding sorts last
    assert (np.diff(filled, axis=1) >= 0).all(), "rows must be sorted by distance, padding at the tail"
    assert (dist[np.isfinite(dist)] < np.float32(radius) ** 2).all()


def searches(case):
    """(name, query level, support level, radius, limit, call) in the reference's call order."""
    cfg = case.config
    r0, limits = cfg["backbone"]["init_radius"], cfg["neighbor_limits"]
    calls = iter(cfg["radius_search"]["calls_in_order"])
    for i in range(num_stages(case)):
        yield f"neighbors_{i}", i, i, r0 * 2**i, limits[i], next(calls)
        if i < num_stages(case) - 1:
            yield f"subsampling_{i}", i + 1, i, r0 * 2**i, limits[i], next(calls)
            yield f"upsampling_{i}", i, i + 1, 2 * r0 * 2**i, limits[i + 1], next(calls)


def test_every_search_of_every_case(case):
    """Fed the stored points_i; upsampling_0 is stored as every 8th row (``__rows``)."""
    level = {}
    for i in range(num_stages(case)):
        level[i] = case.get("preprocess", f"points_{i}"), case.get("preprocess", f"lengths_{i}")
    for name, qi, si, radius, limit, call in searches(case):
        if is_alias(case, "preprocess", name) or is_alias(case, "preprocess", f"{name}__subset"):
            continue  # bitwise the other case's matrix, checked there
        (q, q_len), (s, s_len) = level[qi], level[si]
        assert (call["radius"], call["limit"], call["num_queries"]) == (pytest.approx(radius), limit, len(q))
        ours = radius_neighbors(q, s, q_len, s_len, radius, limit)
        full_width, ties = untruncated(q, s, q_len, s_len, radius, limit)
        assert ties.sum() == call["rows_where_truncation_cuts_a_distance_tie"], name
        assert full_width == call["untruncated_width"], name
        try:
            theirs, rows = case.get("preprocess", name), np.arange(len(q))
        except KeyError:
            theirs, rows = case.get("preprocess", f"{name}__subset"), case.get("preprocess", f"{name}__rows")
            assert ours.shape[1] == theirs.shape[1]
        check_rows(ours[rows], theirs, q[rows], s, radius, ties[rows])


def test_down_up_equals_two_searches(case):
    fine, f_len = case.get("preprocess", "points_1"), case.get("preprocess", "lengths_1")
    coarse, c_len = case.get("preprocess", "points_2"), case.get("preprocess", "lengths_2")
    r = case.config["backbone"]["init_radius"] * 2
    down, up = down_up_neighbors(fine, coarse, f_len, c_len, r, 30, 25)
    np.testing.assert_array_equal(down, radius_neighbors(coarse, fine, c_len, f_len, r, 30))
    np.testing.assert_array_equal(up, radius_neighbors(fine, coarse, f_len, c_len, 2 * r, 25))


@pytest.mark.parametrize("case", UNITS_CASES, indirect=True)
def test_units_against_brute_force(case):
    u = case.npz("units")
    q, s = u["radius_query_points"], u["radius_support_points"]
    radius, limit = float(u["radius_radius"]), int(u["radius_limit"])
    q_len, s_len = u["grid_output_lengths"], u["grid_input_lengths"]
    # Brute force: the full float32 distance matrix of each cloud, (dx*dx + dy*dy) + dz*dz.
    q_cut, s_cut = np.cumsum(q_len), np.cumsum(s_len)
    brute = np.full((len(q), len(s)), np.inf, dtype=np.float32)
    for (qa, qb), (sa, sb) in zip(zip(np.r_[0, q_cut[:-1]], q_cut), zip(np.r_[0, s_cut[:-1]], s_cut)):
        diff = q[qa:qb, None, :] - s[None, sa:sb, :]
        sq = diff[..., 0] * diff[..., 0]
        sq += diff[..., 1] * diff[..., 1]
        sq += diff[..., 2] * diff[..., 2]
        brute[qa:qb, sa:sb] = np.where(sq < np.float32(radius) ** 2, sq, np.inf)
    counts = np.isfinite(brute).sum(1)
    order = np.argsort(brute, axis=1, kind="stable")[:, : counts.max()]
    expected = np.where(np.arange(counts.max()) < counts[:, None], order, len(s))

    unlimited = radius_neighbors(q, s, q_len, s_len, radius, None)
    np.testing.assert_array_equal(unlimited, expected)  # equal distances ordered by index in both
    check_rows(unlimited, u["radius_neighbors_unlimited"], q, s, radius, np.zeros(len(q), bool))
    np.testing.assert_array_equal(radius_neighbors(q, s, q_len, s_len, radius, 0), unlimited)  # C++: <= 0 is none

    limited = radius_neighbors(q, s, q_len, s_len, radius, limit)
    sorted_brute = np.sort(brute, axis=1)
    ties = (counts > limit) & (sorted_brute[:, limit - 1] == sorted_brute[:, limit])
    check_rows(limited, u["radius_neighbors_limit20"], q, s, radius, ties)
    np.testing.assert_array_equal(limited, expected[:, :limit])


def test_strict_float32_radius_and_cloud_isolation():
    r = np.float32(0.5)
    q = np.zeros((1, 3), np.float32)
    s = np.array([[0.5, 0, 0], [np.nextafter(r, np.float32(0)), 0, 0], [0, 0.3, 0.3999]], np.float32)
    got = radius_neighbors(q, s, [1], [3], 0.5, None)
    assert got.tolist() == [[2, 1]]  # 0.5**2 == r**2 is out; 0.09 + 0.15992 < 0.24999997 is nearest
    # Two identical clouds stacked: queries of cloud b only see cloud b.
    rng = np.random.default_rng(0)
    cloud = rng.uniform(0, 1, (300, 3)).astype(np.float32)
    both = np.concatenate([cloud, cloud])
    nbrs = radius_neighbors(both, both, [300, 300], [300, 300], 0.2, 16)
    assert ((nbrs[:300] < 300) | (nbrs[:300] == 600)).all() and ((nbrs[300:] >= 300)).all()
    np.testing.assert_array_equal(np.where(nbrs[300:] < 600, nbrs[300:] - 300, 600), nbrs[:300])
    np.testing.assert_array_equal(nbrs[:, 0], np.arange(600))  # each point is its own nearest neighbour


def test_chunked_and_unpacked_paths_agree(monkeypatch):
    """The paths for very large clouds give identical matrices: row-block partition of the self pairs,
    query blocks for the cross searches, two separate searches instead of one shared enumeration."""
    rng = np.random.default_rng(1)
    fine = rng.uniform(0, 2, (3000, 3)).astype(np.float32)
    coarse = rng.uniform(0, 2, (700, 3)).astype(np.float32)
    lengths_f, lengths_c = [1800, 1200], [400, 300]
    expected = [radius_neighbors(fine, fine, lengths_f, lengths_f, 0.15, 20),
                radius_neighbors(fine, coarse, lengths_f, lengths_c, 0.3, None),
                *down_up_neighbors(fine, coarse, lengths_f, lengths_c, 0.15, 20, 30)]
    monkeypatch.setattr(nb, "_packable", lambda n_rows, n_cols: False)
    monkeypatch.setattr(nb, "_DIST_BITS", 64 - 11 - 8)  # blocks of 256 rows for 1800 columns
    got = [radius_neighbors(fine, fine, lengths_f, lengths_f, 0.15, 20),
           radius_neighbors(fine, coarse, lengths_f, lengths_c, 0.3, None),
           *down_up_neighbors(fine, coarse, lengths_f, lengths_c, 0.15, 20, 30)]
    for a, b in zip(got, expected):
        np.testing.assert_array_equal(a, b)


def test_empty_clouds_and_errors():
    pts = np.random.default_rng(2).uniform(0, 1, (50, 3)).astype(np.float32)
    got = radius_neighbors(pts[:0], pts, [0, 0], [20, 30], 0.3, 10)
    assert got.shape == (0, 0)
    got = radius_neighbors(pts, pts[:30], [20, 30], [0, 30], 1.0, 10)  # r = 1: every query has a neighbour
    assert (got[:20] == 30).all() and (got[20:, 0] < 30).all()
    with pytest.raises(PointCloudError):
        radius_neighbors(pts, pts, [20, 30], [50], 0.3, 10)
    with pytest.raises(PointCloudError):
        radius_neighbors(pts, pts, [20, 20], [20, 30], 0.3, 10)
    with pytest.raises(ConfigError):
        radius_neighbors(pts, pts, [50], [50], 0.0, 10)


def test_kd_tree_nearest_neighbours_are_exact():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(500, 3))
    queries = rng.normal(size=(200, 3))
    dist, idx = kd_tree(points).query(queries, distance_upper_bound=0.3)
    brute = np.linalg.norm(queries[:, None] - points[None], axis=2)
    near = brute.min(axis=1) < 0.3
    assert 0 < near.sum() < len(queries)  # both outcomes occur
    np.testing.assert_array_equal(idx[near], brute[near].argmin(axis=1))
    np.testing.assert_allclose(dist[near], brute[near].min(axis=1), rtol=1e-12)
    assert np.isinf(dist[~near]).all()
