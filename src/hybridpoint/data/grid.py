"""KPConv-style grid subsampling of stacked clouds (ARCHITECTURE.md §1, §10).

Every output point is the barycentre of the input points in one floor-grid cell, computed exactly like the
reference C++ extension: a float32 running sum in input order times ``float32(1 / count)``. The voxel indices
follow the reference's float32 arithmetic, including its origin-rounding quirk (the minimum point may land in
cell -1, which wraps to 2**64 - 1 in the unsigned key).

Far-from-origin clouds lose float32 resolution in the cell test; centring them (in float64) is the caller's
job, see :func:`hybridpoint.data.pyramid.center_clouds`.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from ..errors import ConfigError, PointCloudError

__all__ = ["bounds", "grid_subsample", "voxel_keys", "GridOrder"]

GridOrder = Literal["sorted", "reference"]

# libstdc++ ``std::unordered_map`` bucket counts (``_Prime_rehash_policy``, max load factor 1): the table grows
# to the next count when the n-th distinct key is inserted, n = previous count + 1 (the first insert sizes it to
# 13). Read off GCC's libstdc++ by inserting keys and by chaining ``_M_next_bkt(2 * count)``.
_BUCKET_COUNTS = np.array(
    [13, 29, 59, 127, 257, 541, 1109, 2357, 5087, 10273, 20753, 42043, 85229, 172933, 351061, 712697,
     1447153, 2938679, 5967347, 12117689, 24607243, 49969847, 101473717, 206062531, 418451333, 849749479,
     1725587117, 3504151727],
    dtype=np.uint64,
)


def bounds(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, D) points, N >= 1 -> their per-coordinate minimum and maximum, (D,) each, in the points' dtype
    (exactly ``points.min(0)`` and ``points.max(0)``).

    Reduced column by column: NumPy reduces a strided column with SIMD but ``axis=0`` of an (N, 3) array about
    ten times slower (2 M points: 4 ms against 54 ms), and a large cloud is reduced several times per call.
    """
    points = np.asarray(points)
    lo = np.array([points[:, i].min() for i in range(points.shape[1])], dtype=points.dtype)
    hi = np.array([points[:, i].max() for i in range(points.shape[1])], dtype=points.dtype)
    return lo, hi


def voxel_keys(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """The reference's cell key of every point of ONE cloud.

    Args:
        points: (N, 3) float32, N >= 1.
        voxel_size: cell edge; used as float32, like the C++ ``float`` parameter.

    Returns:
        (N,) uint64 keys ``ix + nx*iy + nx*ny*iz`` in wrap-around arithmetic, with the float32 origin
        ``floor(min * float32(1/v)) * v`` and indices ``floor((p - origin) / v)`` (float32 throughout).
    """
    v = np.float32(voxel_size)
    inv = np.float32(1.0 / np.float64(v))  # C++: ``1. / voxel_size`` in double, then a float multiply
    lo, hi = bounds(points)
    origin = np.floor(lo * inv) * v
    extent = np.floor((hi - origin) / v) + np.float32(1)
    # float -> size_t of a negative cell index wraps like int64 -> uint64 on x86-64 (ARCHITECTURE.md §10).
    cells = np.floor((points - origin) / v).astype(np.int64).view(np.uint64)
    nx, ny = (np.uint64(int(e)) for e in extent[:2])
    return cells[:, 0] + nx * cells[:, 1] + (nx * ny) * cells[:, 2]


def _unordered_map_order(keys: np.ndarray) -> np.ndarray:
    """Iteration order of a libstdc++ ``unordered_map<size_t, .>`` filled with ``keys`` (distinct, in
    insertion order): a permutation of ``range(len(keys))``.

    libstdc++ keeps one singly linked list in which every bucket's keys are contiguous. A key whose bucket is
    empty goes to the list head; otherwise it goes in front of its bucket's keys. So after inserting a
    sequence into a table of ``B`` buckets (hash = identity), the list is the REVERSE of "buckets in order of
    first appearance, keys of a bucket in insertion order". A rehash re-inserts the current list, head first,
    with the same rules into the bigger table, so each table size is one vectorised regrouping of
    ``[current list; keys inserted while the table had that size]``.
    """
    n = len(keys)
    order = np.zeros(0, dtype=np.int64)
    start = 0  # keys[:start] are in the table
    for i, buckets in enumerate(_BUCKET_COUNTS):
        stop = n if i + 1 == len(_BUCKET_COUNTS) else min(n, int(buckets))
        seq = np.concatenate([order, np.arange(start, stop)])
        bucket = keys[seq] % buckets
        _, first, inverse = np.unique(bucket, return_index=True, return_inverse=True)
        order = seq[np.argsort(first[inverse], kind="stable")[::-1]]
        start = stop
        if stop == n:
            break
    return order


def _running_barycentres(points: np.ndarray, inverse: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Per-cell float32 running sum in input order times ``float32(1/count)``: (M, 3) float32.

    ``np.add.at`` is unbuffered and visits the points in order, so each cell's float32 sum is accumulated
    exactly like the C++ loop, starting from +0.0 (``np.sum``/``reduceat`` would sum pairwise instead).
    """
    sums = np.zeros((3, len(counts)), dtype=np.float32)
    for axis in range(3):
        np.add.at(sums[axis], inverse, np.ascontiguousarray(points[:, axis]))
    scale = (1.0 / counts.astype(np.float64)).astype(np.float32)  # C++: float(1.0 / count)
    return (sums * scale).T.copy()


def _subsample_one(points: np.ndarray, voxel_size: float, order: GridOrder) -> np.ndarray:
    keys = voxel_keys(points, voxel_size)
    uniq, first, inverse, counts = np.unique(keys, return_index=True, return_inverse=True, return_counts=True)
    bary = _running_barycentres(points, inverse.reshape(-1), counts)
    if order == "sorted":
        return bary  # ascending key
    insertion = np.argsort(first, kind="stable")  # cells in order of their first point
    return bary[insertion[_unordered_map_order(uniq[insertion])]]


def grid_subsample(
    points: np.ndarray,
    lengths: np.ndarray,
    voxel_size: float,
    order: GridOrder = "sorted",
) -> tuple[np.ndarray, np.ndarray]:
    """Grid-subsample every cloud of a stacked batch.

    Args:
        points: (N, 3) float32, the clouds stacked (cloud b is ``points[sum(lengths[:b]):][:lengths[b]]``).
        lengths: (B,) int64 point counts, each >= 1.
        voxel_size: cell edge in the points' unit (> 0).
        order: ``"sorted"`` (ascending cell key, fastest) or ``"reference"`` (the C++ extension's
            ``unordered_map`` order). For the same input, values are bitwise the reference's in both orders.
            But a barycentre depends on the ORDER of its input points (float32 running sum), so a pyramid
            built in sorted order differs from the reference by float32 round-off from level 2 on, and
            order-sensitive later stages (ISS round-off, NMS ties) need ``"reference"`` for bitwise parity.

    Returns:
        ``(points (M, 3) float32, lengths (B,) int64)``: one barycentre per occupied cell, cloud by cloud.
    """
    if order not in ("sorted", "reference"):
        raise ConfigError(f"grid order must be 'sorted' or 'reference', got {order!r}")
    if not voxel_size > 0:
        raise ConfigError(f"voxel size must be positive, got {voxel_size}")
    points = np.ascontiguousarray(points, dtype=np.float32)
    lengths = np.asarray(lengths, dtype=np.int64).reshape(-1)
    if points.ndim != 2 or points.shape[1] != 3:
        raise PointCloudError(f"points must have shape (N, 3), got {points.shape}")
    if lengths.sum() != len(points) or (lengths < 1).any():
        raise PointCloudError(
            f"cloud lengths {lengths.tolist()} do not split {len(points)} points into non-empty clouds")
    bounds = np.concatenate([[0], np.cumsum(lengths)])
    parts = [_subsample_one(points[a:b], voxel_size, order) for a, b in zip(bounds[:-1], bounds[1:])]
    return np.concatenate(parts), np.array([len(p) for p in parts], dtype=np.int64)
