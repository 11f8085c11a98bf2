"""Radius neighbours of stacked clouds (ARCHITECTURE.md §1, §10).

The reference (nanoflann) keeps a support point iff its squared distance, summed in float32 over x, y, z, is
STRICTLY below ``float32(r)**2``, sorts by that distance and keeps the ``limit`` nearest. Here scipy's
``cKDTree`` enumerates every candidate pair within a slightly larger float64 bound (``query_pairs`` for a
cloud searched in itself, a dual-tree ``sparse_distance_matrix`` otherwise), the exact float32 test is
applied as a mask, and ONE sort of packed ``(row, float32 distance, column)`` uint64 keys orders all rows.
So the kept sets are exact; equal distances are ordered by support index (the reference leaves that order
unspecified, which is why its neighbour SET differs from ours only on rows where the truncation cuts a tie).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree

from ..errors import ConfigError, PointCloudError

__all__ = ["build_trees", "kd_tree", "radius_neighbors", "down_up_neighbors", "neighbor_sq_distances"]

# Relative slack of the float64 candidate bound over the float32 test: float32 squared distances carry a
# relative round-off of a few 2**-24, so 1e-5 can never drop a pair that passes the float32 test.
_BOUND_SLACK = 1e-5
_DIST_BITS = 31  # a non-negative float32's bit pattern, which sorts like the float


def kd_tree(points: np.ndarray) -> cKDTree:
    """A ``cKDTree`` of (N, 3) points with sliding-midpoint splits and unshrunk node boxes.

    SciPy's defaults (median splits, shrunk boxes) cost build time without speeding up radius pair enumeration,
    and on large dense clouds they answer nearest-neighbour queries more slowly too (10 M points: build 3.7 s
    against 2.0 s, 2 M bounded queries 2.7 s against 1.0 s). Every query is exact either way; only which of two
    equidistant points a nearest-neighbour query returns may differ.
    """
    return cKDTree(points, balanced_tree=False, compact_nodes=False)


def build_trees(points: np.ndarray, lengths: np.ndarray) -> list[cKDTree]:
    """One KD-tree per cloud of a stacked array ((N, 3) float32, (B,) lengths)."""
    bounds = np.concatenate([[0], np.cumsum(lengths)])
    return [kd_tree(points[a:b]) for a, b in zip(bounds[:-1], bounds[1:])]


def _bits(n: int) -> int:
    return max(1, (n - 1).bit_length())


def _packable(n_rows: int, n_cols: int) -> bool:
    return _bits(n_rows) + _DIST_BITS + _bits(n_cols) <= 64


def _bound(radius: float) -> tuple[np.float32, float]:
    """(float32 r**2 of the reference's strict test, float64 candidate bound)."""
    r32 = np.float32(radius)
    r2 = r32 * r32
    return r2, float(np.sqrt(np.float64(r2) * (1 + _BOUND_SLACK)))


def _sq_dist_f32(a_xyz: np.ndarray, b_xyz: np.ndarray, a_idx: np.ndarray, b_idx: np.ndarray) -> np.ndarray:
    """float32 ``(dx*dx + dy*dy) + dz*dz`` of pairs; ``*_xyz`` are (3, N) coordinate rows. Symmetric in a, b."""
    dist = np.zeros(a_idx.shape, dtype=np.float32)
    for axis in range(3):
        diff = np.take(a_xyz[axis], a_idx) - np.take(b_xyz[axis], b_idx)
        dist += diff * diff  # 0 + dx*dx is exact: this is the reference's left-to-right float32 sum
    return dist


_SENTINEL = np.uint64(2**64 - 1)  # sorts after every key (a real key's distance field is never all ones: NaN)


def _pack(rows: np.ndarray, cols: np.ndarray, dist: np.ndarray, n_cols: int, tail: int) -> np.ndarray:
    """uint64 keys ``row | distance bits | col`` that sort by row, then distance, then column, followed by
    ``tail`` sentinels (they let :meth:`_Rows.fill` read ``tail`` slots past the last row without clipping)."""
    col_bits = _bits(n_cols)
    key = np.empty(len(rows) + tail, dtype=np.uint64)
    head = key[:len(rows)]
    np.left_shift(rows.view(np.uint64), np.uint64(_DIST_BITS + col_bits), out=head)
    head |= dist.view(np.uint32).astype(np.uint64) << np.uint64(col_bits)
    head |= cols.view(np.uint64)
    key[len(rows):] = _SENTINEL
    return key


class _Rows:
    """One cloud's neighbour rows as SORTED keys (row starts from a binary search), laid out only by
    :meth:`fill`, so that the stacked matrix of all clouds is allocated once."""

    def __init__(self, key: np.ndarray, n_rows: int, n_cols: int, tail: int):
        self.key, self.n_rows, self.col_bits, self.tail = key, n_rows, _bits(n_cols), tail
        row_keys = np.arange(n_rows, dtype=np.uint64) << np.uint64(_DIST_BITS + self.col_bits)  # n_rows may not fit
        self.starts = np.searchsorted(key, row_keys)
        self.counts = np.diff(self.starts, append=len(key) - tail)

    def width(self, limit: int | None) -> int:
        width = int(self.counts.max(initial=0))
        return width if limit is None else min(width, limit)

    def fill(self, out: np.ndarray, limit: int | None, offset: int, pad: int) -> None:
        """Write ``col + offset`` of the ``limit`` nearest into ``out`` ((n_rows, W) int64), pad the rest."""
        width = self.width(limit)
        out[:, width:] = pad
        if width == 0:
            return
        index = self.starts[:, None] + np.arange(width)
        if self.tail < width:
            np.minimum(index, len(self.key) - 1, out=index)
        if width == out.shape[1]:  # contiguous: gather straight into the output
            found = out.view(np.uint64)
            np.take(self.key, index, out=found)
        else:
            found = np.take(self.key, index)
        found &= np.uint64((1 << self.col_bits) - 1)
        found = found.view(np.int64)
        if offset:
            found += offset
        np.putmask(found, np.arange(width) >= self.counts[:, None], pad)
        if width != out.shape[1]:
            out[:, :width] = found


class _Dense:
    """Rows already laid out (the blocked path for very large clouds): (n_rows, w) local columns."""

    def __init__(self, rows: np.ndarray, n_cols: int):
        self.rows, self.n_rows, self.n_cols = rows, len(rows), n_cols

    def width(self, limit: int | None) -> int:
        return self.rows.shape[1]

    def fill(self, out: np.ndarray, limit: int | None, offset: int, pad: int) -> None:
        out[:, self.rows.shape[1]:] = pad
        out[:, :self.rows.shape[1]] = np.where(self.rows < self.n_cols, self.rows + offset, pad)


def _rows_from_pairs(rows: np.ndarray, cols: np.ndarray, dist: np.ndarray, n_rows: int, n_cols: int,
                     limit: int | None) -> _Rows:
    """Sorted rows from (row, col, float32 squared distance) pairs (int64, int64, float32)."""
    tail = limit or 0
    key = _pack(rows, cols, dist, n_cols, tail)
    key.sort()
    return _Rows(key, n_rows, n_cols, tail)


class _Blocks:
    """Consecutive row blocks of one cloud (for clouds whose row and column indices do not pack together)."""

    def __init__(self, blocks: list[_Rows]):
        self.blocks, self.n_rows = blocks, sum(b.n_rows for b in blocks)

    def width(self, limit: int | None) -> int:
        return max((b.width(limit) for b in self.blocks), default=0)

    def fill(self, out: np.ndarray, limit: int | None, offset: int, pad: int) -> None:
        start = 0
        for block in self.blocks:
            block.fill(out[start:start + block.n_rows], limit, offset, pad)
            start += block.n_rows


def _sorted_rows(rows: np.ndarray, cols: np.ndarray, dist: np.ndarray, n_rows: int, n_cols: int,
                 limit: int | None) -> _Rows | _Blocks:
    """:func:`_rows_from_pairs`, split into row blocks (one O(n) radix partition) when the keys would not
    fit in 64 bits."""
    block_bits = 64 - _DIST_BITS - _bits(n_cols)
    if _bits(n_rows) <= block_bits:
        return _rows_from_pairs(rows, cols, dist, n_rows, n_cols, limit)
    size, n_blocks = 1 << block_bits, -(-n_rows // (1 << block_bits))
    block = (rows >> block_bits).astype(np.uint16 if n_blocks <= 1 << 16 else np.uint32)
    order = np.argsort(block, kind="stable")  # radix sort for 16-bit keys
    bounds = np.concatenate([[0], np.cumsum(np.bincount(block, minlength=n_blocks))])
    rows, cols, dist = np.take(rows, order), np.take(cols, order), np.take(dist, order)
    return _Blocks([
        _rows_from_pairs(rows[a:b] - k * size, cols[a:b], dist[a:b], min(size, n_rows - k * size), n_cols, limit)
        for k, (a, b) in enumerate(zip(bounds[:-1], bounds[1:]))])


def _layout(parts: list[_Rows | _Dense | _Blocks], limit: int | None, offsets: np.ndarray, pad: int) -> np.ndarray:
    """Stack per-cloud rows into one (sum n_rows, W) int64 matrix of global indices padded with ``pad``."""
    width = max((p.width(limit) for p in parts), default=0)
    out = np.empty((sum(p.n_rows for p in parts), width), dtype=np.int64)
    start = 0
    for part, offset in zip(parts, offsets):
        part.fill(out[start:start + part.n_rows], limit, int(offset), pad)
        start += part.n_rows
    return out


def _filtered(rows, cols, dist, r2):
    """The pairs with ``dist < r2`` (take() of the kept positions is 2x faster than boolean indexing)."""
    keep = dist < r2
    if keep.all():
        return rows, cols, dist
    keep = np.flatnonzero(keep)
    return np.take(rows, keep), np.take(cols, keep), np.take(dist, keep)


def _self_cloud(points: np.ndarray, tree: cKDTree, radius: float, limit: int | None) -> _Rows | _Blocks:
    """A cloud in itself: each pair i < j is enumerated and measured once (the float32 distance is
    symmetric), then keyed in both directions; every point is its own neighbour at distance 0."""
    n = len(points)
    r2, bound = _bound(radius)
    i, j = np.ascontiguousarray(tree.query_pairs(bound, output_type="ndarray").T)
    xyz = np.ascontiguousarray(points.T)
    i, j, dist = _filtered(i, j, _sq_dist_f32(xyz, xyz, i, j), r2)
    if 2 * _bits(n) + _DIST_BITS > 64:
        diag = np.arange(n)
        return _sorted_rows(np.concatenate([i, j, diag]), np.concatenate([j, i, diag]),
                            np.concatenate([dist, dist, np.zeros(n, np.float32)]), n, n, limit)
    col_bits = _bits(n)
    shift = np.uint64(_DIST_BITS + col_bits)
    middle = dist.view(np.uint32).astype(np.uint64) << np.uint64(col_bits)
    i, j = i.view(np.uint64), j.view(np.uint64)
    diag = np.arange(n, dtype=np.uint64)
    tail = limit or 0
    key = np.concatenate([(i << shift) | middle | j, (j << shift) | middle | i, (diag << shift) | diag,
                          np.full(tail, _SENTINEL)])
    key.sort()
    return _Rows(key, n, n, tail)


def _cross_pairs(q_tree: cKDTree, s_tree: cKDTree, bound: float) -> tuple[np.ndarray, np.ndarray]:
    pairs = q_tree.sparse_distance_matrix(s_tree, bound, output_type="ndarray")
    return np.ascontiguousarray(pairs["i"]), np.ascontiguousarray(pairs["j"])  # take() is 4x faster on these


def _cross_cloud(queries: np.ndarray, supports: np.ndarray, q_tree: cKDTree | None, s_tree: cKDTree,
                 radius: float, limit: int | None) -> _Rows | _Dense:
    n_q, n_s = len(queries), len(supports)
    r2, bound = _bound(radius)
    q_xyz, s_xyz = np.ascontiguousarray(queries.T), np.ascontiguousarray(supports.T)
    block = 1 << (64 - _DIST_BITS - _bits(n_s))  # query rows per block whose keys still pack into 64 bits
    if n_q <= block:
        rows, cols = _cross_pairs(q_tree if q_tree is not None else kd_tree(queries), s_tree, bound)
        dist = _sq_dist_f32(q_xyz, s_xyz, rows, cols)
        return _rows_from_pairs(*_filtered(rows, cols, dist, r2), n_q, n_s, limit)
    # Very large clouds: spatially compact query blocks (z slabs) keep keys packable and temporaries small.
    order = np.argsort(queries[:, 2], kind="stable")
    blocks = [order[start:start + block] for start in range(0, n_q, block)]
    parts = []
    for idx in blocks:
        rows, cols = _cross_pairs(kd_tree(queries[idx]), s_tree, bound)
        dist = _sq_dist_f32(q_xyz, s_xyz, np.take(idx, rows), cols)
        parts.append(_rows_from_pairs(*_filtered(rows, cols, dist, r2), len(idx), n_s, limit))
    local = _layout(parts, limit, np.zeros(len(parts), dtype=np.int64), n_s)
    out = np.empty_like(local)
    out[np.concatenate(blocks)] = local
    return _Dense(out, n_s)


def _check(queries, supports, q_lengths, s_lengths, radius):
    queries = np.ascontiguousarray(queries, dtype=np.float32)
    supports = np.ascontiguousarray(supports, dtype=np.float32)
    q_lengths = np.asarray(q_lengths, dtype=np.int64).reshape(-1)
    s_lengths = np.asarray(s_lengths, dtype=np.int64).reshape(-1)
    if len(q_lengths) != len(s_lengths):
        raise PointCloudError(f"{len(q_lengths)} query clouds but {len(s_lengths)} support clouds")
    if q_lengths.sum() != len(queries) or s_lengths.sum() != len(supports):
        raise PointCloudError("cloud lengths do not add up to the number of query / support points")
    if not radius > 0:
        raise ConfigError(f"search radius must be positive, got {radius}")
    return queries, supports, q_lengths, s_lengths


def _no_limit(limit: int | None) -> int | None:
    return None if limit is not None and limit <= 0 else limit


def _split(points: np.ndarray, lengths: np.ndarray) -> list[np.ndarray]:
    return np.split(points, np.cumsum(lengths)[:-1])


def _offsets(lengths: np.ndarray) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)


def _empty(n_rows: int, n_cols: int) -> _Dense:
    return _Dense(np.zeros((n_rows, 0), dtype=np.int64), n_cols)


def radius_neighbors(
    queries: np.ndarray,
    supports: np.ndarray,
    q_lengths: np.ndarray,
    s_lengths: np.ndarray,
    radius: float,
    limit: int | None,
    q_trees: Sequence[cKDTree] | None = None,
    s_trees: Sequence[cKDTree] | None = None,
) -> np.ndarray:
    """The reference's stacked radius search.

    Args:
        queries: (Nq, 3) float32, stacked clouds with ``q_lengths`` (B,).
        supports: (Ns, 3) float32, stacked clouds with ``s_lengths`` (B,); queries of cloud b search only the
            supports of cloud b.
        radius: a support is a neighbour iff its float32 squared distance < ``float32(radius)**2``.
        limit: keep the ``limit`` nearest; ``None`` (or <= 0, the C++ convention) keeps all.
        q_trees, s_trees: optional :func:`build_trees` of ``queries`` / ``supports`` (the pyramid reuses them).

    Returns:
        (Nq, W) int64 global indices into ``supports``, each row sorted by ascending distance (equal distances
        by index), padded at the row tail with ``Ns``; ``W = min(limit, largest neighbour count)``.
    """
    queries, supports, q_lengths, s_lengths = _check(queries, supports, q_lengths, s_lengths, radius)
    limit = _no_limit(limit)
    self_search = np.array_equal(q_lengths, s_lengths) and (queries is supports or np.array_equal(queries, supports))
    s_trees = s_trees or build_trees(supports, s_lengths)
    parts = []
    for b, (q, s) in enumerate(zip(_split(queries, q_lengths), _split(supports, s_lengths))):
        if len(q) == 0 or len(s) == 0:
            parts.append(_empty(len(q), len(s)))
        elif self_search:
            parts.append(_self_cloud(s, s_trees[b], radius, limit))
        else:
            parts.append(_cross_cloud(q, s, q_trees[b] if q_trees else None, s_trees[b], radius, limit))
    return _layout(parts, limit, _offsets(s_lengths), len(supports))


def down_up_neighbors(
    fine: np.ndarray,
    coarse: np.ndarray,
    f_lengths: np.ndarray,
    c_lengths: np.ndarray,
    radius: float,
    down_limit: int | None,
    up_limit: int | None,
    f_trees: Sequence[cKDTree] | None = None,
    c_trees: Sequence[cKDTree] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The pyramid's two cross searches between consecutive levels, from ONE pair enumeration.

    Returns ``(subsampling, upsampling)``, exactly ``radius_neighbors(coarse, fine, ..., radius, down_limit)``
    and ``radius_neighbors(fine, coarse, ..., 2 * radius, up_limit)``: the pairs within ``2 * radius`` are
    enumerated once, and the float32 distance is symmetric, so the subsampling rows are the transposed pairs
    that also pass the ``radius`` test.
    """
    fine, coarse, f_lengths, c_lengths = _check(fine, coarse, f_lengths, c_lengths, radius)
    down_limit, up_limit = _no_limit(down_limit), _no_limit(up_limit)
    f_trees = f_trees or build_trees(fine, f_lengths)
    c_trees = c_trees or build_trees(coarse, c_lengths)
    r2_down, _ = _bound(radius)
    r2_up, bound_up = _bound(2 * radius)
    downs, ups = [], []
    for b, (f, c) in enumerate(zip(_split(fine, f_lengths), _split(coarse, c_lengths))):
        if len(f) == 0 or len(c) == 0:
            downs.append(_empty(len(c), len(f)))
            ups.append(_empty(len(f), len(c)))
        elif not _packable(len(f), len(c)):
            downs.append(_cross_cloud(c, f, c_trees[b], f_trees[b], radius, down_limit))
            ups.append(_cross_cloud(f, c, f_trees[b], c_trees[b], 2 * radius, up_limit))
        else:
            rows, cols = _cross_pairs(f_trees[b], c_trees[b], bound_up)  # rows: fine, cols: coarse
            dist = _sq_dist_f32(np.ascontiguousarray(f.T), np.ascontiguousarray(c.T), rows, cols)
            rows, cols, dist = _filtered(rows, cols, dist, r2_up)
            ups.append(_rows_from_pairs(rows, cols, dist, len(f), len(c), up_limit))
            rows, cols, dist = _filtered(rows, cols, dist, r2_down)
            downs.append(_rows_from_pairs(cols, rows, dist, len(c), len(f), down_limit))
    return (_layout(downs, down_limit, _offsets(f_lengths), len(fine)),
            _layout(ups, up_limit, _offsets(c_lengths), len(coarse)))


def neighbor_sq_distances(queries: np.ndarray, supports: np.ndarray, neighbors: np.ndarray) -> np.ndarray:
    """float32 squared distances of a neighbour matrix ((Nq, W) global indices, padding = len(supports)), in
    the reference's arithmetic; inf at padded slots. Returns (Nq, W) float32."""
    valid = neighbors < len(supports)
    rows = np.broadcast_to(np.arange(len(neighbors))[:, None], neighbors.shape)
    q_xyz = np.ascontiguousarray(np.asarray(queries, np.float32).T)
    s_xyz = np.ascontiguousarray(np.asarray(supports, np.float32).T)
    dist = _sq_dist_f32(q_xyz, s_xyz, rows, np.where(valid, neighbors, 0))
    dist[~valid] = np.inf
    return dist
