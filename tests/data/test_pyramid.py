"""The whole pyramid from ``input.npz`` against ``preprocess.npz``, calibration, batching and validation."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from hybridpoint.config import from_reference_config, get_config
from hybridpoint.data.neighbors import radius_neighbors
from hybridpoint.data.pyramid import Pyramid, build_pyramid, calibrate_neighbor_limits, center_clouds
from hybridpoint.errors import ConfigError, PointCloudError
from tests.conftest import HYBRIDPOINT_CASES
from tests.data.test_grid import bits, num_stages, sorted_rows
from tests.data.test_neighbors import searches
from tests.parity_tolerances import TOLERANCES


def stored_nodes_sampler(case):
    """A node sampler that returns the reference's nodes of the cloud whose grid points it is given, so that
    these tests do not depend on the hybrid sampler. Clouds are recognised by their grid points to within
    1e-4 m: the "sorted" grid order sums cells in another order, so levels >= 2 differ by float32 round-off
    (a few ulp of coordinates up to 80 m), and the sampler runs in threads, so call order says nothing."""
    last = num_stages(case) - 1

    def per_cloud(points: str, lengths: str) -> list[np.ndarray]:
        return np.split(case.get("preprocess", points), np.cumsum(case.get("preprocess", lengths))[:-1])

    nodes = per_cloud(f"points_{last}", f"lengths_{last}")
    grids = per_cloud(f"grid_points_{last}", f"grid_lengths_{last}")
    z = case.npz("preprocess")
    salient = [int(z[k]) if k in z.files else 0 for k in ("ref_length_iss", "src_length_iss")]

    def sampler(iss_points, grid_points, cfg):
        for cloud, grid in enumerate(grids):
            if len(grid) == len(grid_points) and cKDTree(grid).query(grid_points)[0].max() < 1e-4:
                return nodes[cloud], salient[cloud]
        raise AssertionError("grid points of an unknown cloud")

    return sampler, salient


def inputs(case):
    z = case.npz("input")
    return [z["ref_points"], z["src_points"]]


def config_of(case):
    return from_reference_config(case.config)


def test_pyramid_matches_preprocess(case):
    sampler, salient = stored_nodes_sampler(case)
    pyr = build_pyramid(inputs(case), config_of(case), node_sampler=sampler, grid_order="reference")
    stages = num_stages(case)
    assert pyr.num_stages == stages and pyr.num_clouds == 2
    for i in range(stages):
        np.testing.assert_array_equal(bits(pyr.points[i]), bits(case.get("preprocess", f"points_{i}")))
        np.testing.assert_array_equal(pyr.lengths[i], case.get("preprocess", f"lengths_{i}"))
    np.testing.assert_array_equal(bits(np.concatenate(pyr.grid_last)),
                                  bits(case.get("preprocess", f"grid_points_{stages - 1}")))
    assert pyr.num_salient.tolist() == salient
    # The matrices are the searches of the reference's call table (radius, limit, levels) on these points;
    # test_neighbors checks those searches against the stored matrices row by row.
    for name, qi, si, radius, limit, call in searches(case):
        kind, level = name.rsplit("_", 1)
        ours = getattr(pyr, kind)[int(level)]
        direct = radius_neighbors(pyr.points[qi], pyr.points[si], pyr.lengths[qi], pyr.lengths[si], radius, limit)
        np.testing.assert_array_equal(ours, direct, err_msg=name)
        key = f"{name}__subset" if name == "upsampling_0" else name  # stored as every 8th row
        assert ours.shape == (call["num_queries"], case.get("preprocess", key).shape[1])


@pytest.mark.parametrize("case", HYBRIDPOINT_CASES, indirect=True)  # GeoTransformer levels 0-2 are 3DMatch's
def test_sorted_grid_order(case):
    """Level 1 is bitwise the same set. Deeper levels sum each cell in a different input order, so they
    match the reference only to float32 round-off (tests/parity_tolerances.py); the calibrated limits do not
    change."""
    sampler, _ = stored_nodes_sampler(case)
    pyr = build_pyramid(inputs(case), config_of(case), node_sampler=sampler)
    tol = TOLERANCES["grid_points_kitti" if num_stages(case) == 5 else "grid_points_3dmatch"].atol
    for i in range(1, num_stages(case) - 1):
        ours, theirs = pyr.points[i], case.get("preprocess", f"points_{i}")
        np.testing.assert_array_equal(pyr.lengths[i], case.get("preprocess", f"lengths_{i}"))
        if i == 1:
            np.testing.assert_array_equal(sorted_rows(ours), sorted_rows(theirs))
        else:
            assert cKDTree(theirs).query(ours)[0].max() <= tol
    limits = calibrate_neighbor_limits([inputs(case)], config_of(case), node_sampler=sampler)
    assert limits == case.config["neighbor_limits_calibrated_on_this_pair"]


def test_calibrated_limits(case):
    sampler, _ = stored_nodes_sampler(case)
    limits = calibrate_neighbor_limits([inputs(case)], config_of(case), node_sampler=sampler,
                                       grid_order="reference")
    assert limits == case.config["neighbor_limits_calibrated_on_this_pair"]


@pytest.mark.parametrize("case", ["geotransformer_3dmatch_small"], indirect=True)
def test_calibration_stops_after_threshold(case):
    batches = iter([inputs(case), "never consumed"])  # the pair has > 700 samples on every level
    calibrate_neighbor_limits(batches, config_of(case), sample_threshold=700)
    assert next(batches) == "never consumed"
    with pytest.raises(PointCloudError):
        calibrate_neighbor_limits([], config_of(case))


def _first_k_salient(iss_points, grid_points, cfg):
    """Stub sampler: grid points reversed, the first 3 called salient."""
    return grid_points[::-1].copy(), min(3, len(grid_points))


def test_two_pairs_equal_two_single_runs():
    rng = np.random.default_rng(0)
    cfg = get_config("3dmatch")
    clouds = [rng.uniform(0, s, (n, 3)).astype(np.float32) * [1, 1, 0.3] for n, s in
              [(4000, 1.5), (3000, 1.2), (2500, 1.0), (3500, 1.4)]]
    batch = build_pyramid(clouds, cfg, node_sampler=_first_k_salient)
    singles = [build_pyramid(clouds[:2], cfg, node_sampler=_first_k_salient),
               build_pyramid(clouds[2:], cfg, node_sampler=_first_k_salient)]
    assert batch.num_clouds == 4 and batch.num_salient.tolist() == [3, 3, 3, 3]
    for i in range(cfg.pyramid.num_stages):
        np.testing.assert_array_equal(batch.points[i], np.concatenate([p.points[i] for p in singles]))
        np.testing.assert_array_equal(batch.lengths[i], np.concatenate([p.lengths[i] for p in singles]))
    n_first = [len(p) for p in singles[0].points]
    n_total = [len(p) for p in batch.points]

    def shifted(single: np.ndarray, support_level: int, pair: int) -> np.ndarray:
        n_single = len(singles[pair].points[support_level])
        offset = n_first[support_level] if pair else 0
        return np.where(single < n_single, single + offset, n_total[support_level])

    for kind, support in (("neighbors", lambda i: i), ("subsampling", lambda i: i), ("upsampling", lambda i: i + 1)):
        for i, matrix in enumerate(getattr(batch, kind)):
            parts = [shifted(getattr(p, kind)[i], support(i), pair) for pair, p in enumerate(singles)]
            width = matrix.shape[1]
            assert width == max(p.shape[1] for p in parts)
            pad = n_total[support(i)]
            expected = np.concatenate([np.pad(p, ((0, 0), (0, width - p.shape[1])), constant_values=pad)
                                       for p in parts])
            np.testing.assert_array_equal(matrix, expected, err_msg=f"{kind}_{i}")


def test_default_sampler_end_to_end(case):
    """Integration with hybridpoint.data.hybrid: the nodes are the reference's, bitwise and in order."""
    pytest.importorskip("hybridpoint.data.hybrid")
    pyr = build_pyramid(inputs(case), config_of(case), grid_order="reference")
    last = num_stages(case) - 1
    np.testing.assert_array_equal(bits(pyr.points[last]), bits(case.get("preprocess", f"points_{last}")))
    _, salient = stored_nodes_sampler(case)
    assert pyr.num_salient.tolist() == salient


def test_to_torch():
    rng = np.random.default_rng(1)
    clouds = [rng.uniform(0, 1, (2000, 3)).astype(np.float32) for _ in range(2)]
    pyr = build_pyramid(clouds, get_config("3dmatch"), node_sampler=_first_k_salient)
    data = pyr.to_torch("cpu")
    assert isinstance(pyr, Pyramid)
    assert [t.dtype for t in data["points"]] == [torch.float32] * 4
    assert [t.dtype for t in data["neighbors"] + data["subsampling"] + data["upsampling"]] == [torch.int64] * 10
    assert data["num_salient"].tolist() == [3, 3] and data["features"].shape == (len(pyr.points[0]), 1)
    assert torch.equal(data["neighbors"][2], torch.from_numpy(pyr.neighbors[2]))


def test_validation_errors():
    cfg = get_config("3dmatch")
    rng = np.random.default_rng(2)
    good = rng.uniform(0, 1, (3000, 3)).astype(np.float32)
    tiny = rng.uniform(0.01, 0.19, (12, 3)).astype(np.float32)  # one 0.2 m cell
    with pytest.raises(PointCloudError, match=r"^cloud 1 \(src\) has only 1 point after grid subsampling at 0.2 m"):
        build_pyramid([good, tiny], cfg, node_sampler=_first_k_salient)
    with pytest.raises(PointCloudError, match=r"cloud 0 \(ref\) is empty"):
        build_pyramid([good[:0], good], cfg)
    with pytest.raises(PointCloudError, match=r"shape \(3000, 2\)"):
        build_pyramid([good[:, :2], good], cfg)
    bad = good.copy()
    bad[5, 1] = np.nan
    with pytest.raises(PointCloudError, match=r"cloud 1 \(src\) contains NaN"):
        build_pyramid([good, bad], cfg)
    with pytest.raises(ConfigError, match="3 neighbour limits given for a 4-stage pyramid"):
        build_pyramid([good, good], cfg, neighbor_limits=[38, 36, 36])
    with pytest.raises(ConfigError, match="positive integers"):
        build_pyramid([good, good], cfg, neighbor_limits=[38, 36, 0, 38])
    with pytest.raises(ConfigError, match="calibrate_neighbor_limits"):
        build_pyramid([good, good], get_config("kitti"))  # the KITTI preset ships no limits
    with pytest.raises(PointCloudError, match=r"cloud 0 \(ref\) has only 0 nodes"):
        build_pyramid([good, good], cfg, node_sampler=lambda iss, grid, c: (grid[:0], 0))


def test_center_clouds_shared_and_per_cloud():
    rng = np.random.default_rng(3)
    a, b = rng.uniform(0, 1, (100, 3)) + 5e5, rng.uniform(0, 1, (80, 3)) + 5e5 + 3.0
    (ca, cb), offsets = center_clouds([a, b])
    assert ca.dtype == np.float32 and offsets.dtype == np.float64
    np.testing.assert_allclose(ca.astype(np.float64) + offsets[0], a, atol=1e-6)
    np.testing.assert_allclose(cb.mean(0), 0, atol=1e-6)
    (sa, sb), shared = center_clouds([a, b], shared=True)
    np.testing.assert_array_equal(shared[0], shared[1])
    np.testing.assert_allclose(sb.mean(0) - sa.mean(0), b.mean(0) - a.mean(0), atol=1e-5)


def test_skip_unused_upsampling_and_timings():
    rng = np.random.default_rng(4)
    clouds = [rng.uniform(0, 1.5, (3000, 3)).astype(np.float32) for _ in range(2)]
    cfg = get_config("3dmatch")
    full = build_pyramid(clouds, cfg, node_sampler=_first_k_salient)
    timings: dict[str, float] = {}
    lean = build_pyramid(clouds, cfg, node_sampler=_first_k_salient, full_upsampling=False, timings=timings,
                         workers=1)
    assert lean.upsampling[0].shape == (len(full.points[0]), 0)
    for a, b in zip(full.neighbors + full.subsampling + full.upsampling[1:],
                    lean.neighbors + lean.subsampling + lean.upsampling[1:]):
        np.testing.assert_array_equal(a, b)
    assert set(timings) == {"grid", "nodes", "neighbors"} and all(t >= 0 for t in timings.values())
