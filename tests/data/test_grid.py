"""Grid subsampling against the reference vectors (parity README §4-5) and hand-made oracles."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hybridpoint.data.grid import _BUCKET_COUNTS, bounds, grid_subsample, voxel_keys
from hybridpoint.data.pyramid import center_clouds
from hybridpoint.errors import ConfigError, PointCloudError
from tests.conftest import Case


def is_alias(case: Case, stem: str, key: str) -> bool:
    """The array is stored in another case's file (so it is checked there)."""
    z = case.npz(stem)
    return key not in z.files and "__aliases__" in z.files and \
        json.loads(str(z["__aliases__"])).get(key, "").startswith("../")


def num_stages(case: Case) -> int:
    return int(case.config["backbone"]["num_stages"])


def bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float32).view(np.uint32)


def sorted_rows(a: np.ndarray) -> np.ndarray:
    """Rows ordered by their bit patterns (set comparison that is still bitwise)."""
    b = bits(a)
    return b[np.lexsort(b.T[::-1])]


# --------------------------------------------------------------------------------------- reference vectors


def test_levels_bitwise_in_reference_order(case):
    """Every grid level of every case, fed the stored previous level: same points, same order, same bits."""
    voxel = case.config["backbone"]["init_voxel_size"]
    prev, prev_len = case.get("preprocess", "points_0"), case.get("preprocess", "lengths_0")
    for level in range(1, num_stages(case)):
        points, lengths = grid_subsample(prev, prev_len, voxel * 2**level, order="reference")
        expected = case.get("preprocess", f"grid_points_{level}")
        np.testing.assert_array_equal(lengths, case.get("preprocess", f"grid_lengths_{level}"))
        np.testing.assert_array_equal(bits(points), bits(expected), err_msg=f"level {level}")
        prev, prev_len = expected, lengths


def test_levels_as_sets_in_sorted_order(case):
    """The default order is different but each cloud's points are bitwise the same set."""
    voxel = case.config["backbone"]["init_voxel_size"]
    prev, prev_len = case.get("preprocess", "points_0"), case.get("preprocess", "lengths_0")
    for level in range(1, num_stages(case)):
        points, lengths = grid_subsample(prev, prev_len, voxel * 2**level)
        expected = case.get("preprocess", f"grid_points_{level}")
        np.testing.assert_array_equal(lengths, case.get("preprocess", f"grid_lengths_{level}"))
        cut = np.cumsum(lengths)[:-1]
        for ours, theirs in zip(np.split(points, cut), np.split(expected, cut)):
            np.testing.assert_array_equal(sorted_rows(ours), sorted_rows(theirs))
        assert not np.array_equal(bits(points), bits(expected)), "sorted order should differ from the C++ order"
        prev, prev_len = expected, lengths


def test_units_grid(case):
    if not case.has("units"):
        pytest.skip(f"{case.name} has no units.npz")
    u = case.npz("units")
    points, lengths = grid_subsample(u["grid_input_points"], u["grid_input_lengths"], float(u["grid_voxel_size"]),
                                     order="reference")
    np.testing.assert_array_equal(lengths, u["grid_output_lengths"])
    np.testing.assert_array_equal(bits(points), bits(u["grid_output_points"]))


# --------------------------------------------------------------------------------------- independent oracles


def _literal_unordered_map_order(keys: list[int]) -> list[int]:
    """parity README §5 item 4, written literally: a singly linked list and a bucket table pointing at the
    node BEFORE each bucket's first key (``HEAD`` = the list head sentinel), rehashing at the listed sizes."""
    head = "HEAD"

    def insert(nxt, buckets, count, key):
        b = key % count
        if b in buckets:  # non-empty bucket: in front of its first key
            before = buckets[b]
            nxt[key], nxt[before] = nxt[before], key
        else:  # empty bucket: at the list head; the old head's bucket now starts after the new key
            old = nxt[head]
            nxt[key], nxt[head] = old, key
            buckets[b] = head
            if old is not None:
                buckets[old % count] = key

    nxt, buckets, count = {head: None}, {}, 1
    sizes = iter(int(c) for c in _BUCKET_COUNTS)
    for n, key in enumerate(keys, start=1):
        if n == 1 or n == count + 1:  # 1, 14, 30, 60, ...: rehash, re-inserting the list head first
            count = next(sizes)
            old, node = nxt, nxt[head]
            nxt, buckets = {head: None}, {}
            while node is not None:
                insert(nxt, buckets, count, node)
                node = old[node]
        insert(nxt, buckets, count, key)
    out, node = [], nxt[head]
    while node is not None:
        out.append(node)
        node = nxt[node]
    return out


def _loop_barycentres(points: np.ndarray, keys: np.ndarray) -> dict[int, np.ndarray]:
    """Per-cell float32 running sum in input order times float32(1/count), one point at a time."""
    sums: dict[int, np.ndarray] = {}
    counts: dict[int, int] = {}
    for p, k in zip(points, keys.tolist()):
        sums[k] = sums.get(k, np.zeros(3, np.float32)) + p  # float32 + float32
        counts[k] = counts.get(k, 0) + 1
    return {k: s * np.float32(1.0 / counts[k]) for k, s in sums.items()}


@pytest.mark.parametrize("seed, n, voxel", [(0, 6000, 0.05), (1, 3000, 0.4), (2, 40000, 0.03)])
def test_random_clouds_against_literal_oracles(seed, n, voxel):
    """Order: the literal linked-list emulation (up to 10273 buckets for seed 2). Values: a scalar loop.
    Cells with 10-60 points exercise the sequential (not pairwise) float32 sum."""
    rng = np.random.default_rng(seed)
    points = (rng.standard_normal((n, 3)) * [1.0, 0.5, 0.2] + [3.0, -2.0, 0.7]).astype(np.float32)
    keys = voxel_keys(points, voxel)
    _, first = np.unique(keys, return_index=True)
    insertion = keys[np.sort(first)].tolist()
    oracle = _loop_barycentres(points, keys)
    expected = np.stack([oracle[k] for k in _literal_unordered_map_order(insertion)])
    got, lengths = grid_subsample(points, np.array([n]), voxel, order="reference")
    assert lengths.tolist() == [len(insertion)]
    np.testing.assert_array_equal(bits(got), bits(expected))
    if seed == 1:  # the oracle is discriminating: float64 means differ from the float32 running sums
        mean64 = np.stack([points[keys == k].astype(np.float64).mean(0) for k in insertion]).astype(np.float32)
        assert not np.array_equal(bits(mean64), bits(np.stack([oracle[k] for k in insertion])))


def test_hand_computed_cells_and_negative_zero():
    points = np.array([[0.01, 0.01, -0.0], [0.02, 0.03, -0.0], [0.26, 0.0, 0.1]], dtype=np.float32)
    got, lengths = grid_subsample(points, np.array([3]), 0.25)
    assert lengths.tolist() == [2]
    first = (np.zeros(3, np.float32) + points[0] + points[1]) * np.float32(0.5)  # the C++ sum starts at +0.0
    np.testing.assert_array_equal(bits(got), bits(np.stack([first, points[2]])))
    assert not np.signbit(got[0, 2]), "+0.0 + -0.0 + -0.0 is +0.0"


def test_origin_rounding_quirk_wraps_index_minus_one():
    """x = -1.65000009537 (float32), v = 0.05: origin floor(x * float32(20)) * v = -1.65f > x, so the minimum
    point lands in cell -1, whose unsigned key wraps to 2**64 - 1 (parity README §5 item 2)."""
    x = np.float32(-1.6500000953674316)
    points = np.array([[x, 0, 0], [x + np.float32(0.02), 0, 0]], dtype=np.float32)
    assert voxel_keys(points, 0.05).tolist() == [2**64 - 1, 0]
    got, _ = grid_subsample(points, np.array([2]), 0.05, order="reference")
    np.testing.assert_array_equal(bits(sorted_rows(got)), bits(sorted_rows(points)))


def test_far_from_origin_is_the_callers_job():
    """A cloud at 1e6 m: centring in float64 first gives the same partition as the cloud near the origin;
    float32 at 1e6 m (ulp 0.0625 m) would not."""
    rng = np.random.default_rng(3)
    cloud = rng.uniform(-2, 2, (5000, 3))
    far = cloud + np.array([1e6, -2e6, 3e5])
    (near_c, far_c), offsets = center_clouds([cloud, far])
    np.testing.assert_allclose(offsets[1] - offsets[0], [1e6, -2e6, 3e5])

    def partition(points):  # each point labelled by the first point of its cell
        _, first, inverse = np.unique(voxel_keys(points, 0.025), return_index=True, return_inverse=True)
        return first[inverse]

    np.testing.assert_array_equal(partition(far_c), partition(near_c))
    assert not np.array_equal(partition(far.astype(np.float32)), partition(near_c))


def test_batch_is_per_cloud_and_errors():
    rng = np.random.default_rng(4)
    a, b = rng.uniform(0, 1, (500, 3)).astype(np.float32), rng.uniform(5, 6, (300, 3)).astype(np.float32)
    both, lengths = grid_subsample(np.concatenate([a, b]), np.array([500, 300]), 0.2, order="reference")
    one, _ = grid_subsample(a, np.array([500]), 0.2, order="reference")
    two, _ = grid_subsample(b, np.array([300]), 0.2, order="reference")
    np.testing.assert_array_equal(bits(both), bits(np.concatenate([one, two])))
    assert lengths.tolist() == [len(one), len(two)]
    with pytest.raises(ConfigError):
        grid_subsample(a, np.array([500]), 0.2, order="hash")
    with pytest.raises(PointCloudError):
        grid_subsample(a, np.array([400]), 0.2)
    with pytest.raises(PointCloudError):
        grid_subsample(a, np.array([500, 0]), 0.2)


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.int64])
def test_bounds_are_the_axis_minimum_and_maximum(dtype):
    points = (np.random.default_rng(0).normal(size=(1001, 3)) * 100).astype(dtype)
    lo, hi = bounds(points)
    assert lo.dtype == hi.dtype == dtype
    np.testing.assert_array_equal(lo, points.min(axis=0))
    np.testing.assert_array_equal(hi, points.max(axis=0))
