"""Hybrid point sampler against the reference vectors (parity README §3 preprocess/units (a), §4, §5) and hand
computed cases. Tolerances: the README asks for points exact and λ3 to rtol 1e-6; the implementation follows the
reference's arithmetic step by step, so λ3, the salient order and the torch distance are checked bitwise as well
(on KITTI-like data the salient ORDER depends on round-off λ3 of 1-2-neighbour candidates, README §5)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hybridpoint.config import SamplerConfig, from_reference_config
from hybridpoint.data.hybrid import (
    iss_eigenvalues,
    iss_salient_points,
    nearest_salient_distance,
    nonsalient_points,
    sample_nodes,
)
from hybridpoint.errors import ConfigError, PointCloudError
from tests.conftest import Case

HYBRID_CASES = ["hybridpoint_3dmatch", "hybridpoint_kitti_small"]
CLOUDS = ["ref", "src"]


@pytest.fixture(params=HYBRID_CASES, scope="module")
def hcase(request) -> Case:
    return Case(request.param)


def _sampler(case: Case) -> SamplerConfig:
    return from_reference_config(case.config).sampler


def _split(z, key: str, level: int, cloud: str) -> np.ndarray:
    points, n_ref = z[f"{key}_{level}"], int(z[f"{key.replace('points', 'lengths')}_{level}"][0])
    return points[:n_ref] if cloud == "ref" else points[n_ref:]


def _last(z) -> int:
    return len(z["levels"]) - 1


# ------------------------------------------------------------------------------------------ parity: preprocess


@pytest.mark.parametrize("cloud", CLOUDS)
def test_iss_candidates_and_salient_match_reference(hcase: Case, cloud: str) -> None:
    z, cfg = hcase.npz("preprocess"), _sampler(hcase)
    iss_input = z[f"{cloud}_iss_input"]
    np.testing.assert_array_equal(iss_input, _split(z, "points", _last(z) - 1, cloud))
    salient, candidates, lambda3 = iss_salient_points(
        iss_input, cfg.iss_radius, cfg.nms_radius, cfg.gamma21, cfg.gamma32, cfg.max_num, return_candidates=True
    )
    np.testing.assert_array_equal(candidates, z[f"{cloud}_iss_candidates"])
    assert lambda3.dtype == np.float64 and candidates.dtype == np.float32
    np.testing.assert_allclose(lambda3, z[f"{cloud}_iss_candidates_lambda3"], rtol=1e-6, atol=0)
    np.testing.assert_array_equal(salient, z[f"{cloud}_salient"])  # values and NMS pick order
    assert len(salient) == int(z[f"{cloud}_length_iss"])


@pytest.mark.parametrize("cloud", CLOUDS)
def test_iss_lambda3_is_bitwise(hcase: Case, cloud: str) -> None:
    z, cfg = hcase.npz("preprocess"), _sampler(hcase)
    _, _, lambda3 = iss_salient_points(z[f"{cloud}_iss_input"], cfg.iss_radius, cfg.nms_radius, return_candidates=True)
    np.testing.assert_array_equal(lambda3, z[f"{cloud}_iss_candidates_lambda3"])


@pytest.mark.parametrize("cloud", CLOUDS)
def test_nonsalient_mask_and_distance_match_reference(hcase: Case, cloud: str) -> None:
    z, cfg = hcase.npz("preprocess"), _sampler(hcase)
    grid = _split(z, "grid_points", _last(z), cloud)
    salient = z[f"{cloud}_salient"]
    # Same float32 torch formula as the reference (expanded |x|²-2xy+|y|²), hence exact.
    np.testing.assert_array_equal(
        nearest_salient_distance(grid, salient), z[f"{cloud}_superpoint_nearest_salient_dist"]
    )
    points, mask = nonsalient_points(grid, salient, cfg.sigma_nonsalient)
    np.testing.assert_array_equal(mask, z[f"{cloud}_nonsalient_mask"])
    np.testing.assert_array_equal(points, z[f"{cloud}_nonsalient"])


@pytest.mark.parametrize("cloud", CLOUDS)
def test_hybrid_nodes_equal_last_level(hcase: Case, cloud: str) -> None:
    z, cfg = hcase.npz("preprocess"), _sampler(hcase)
    last = _last(z)
    nodes, num_salient = sample_nodes(z[f"{cloud}_iss_input"], _split(z, "grid_points", last, cloud), cfg)
    np.testing.assert_array_equal(nodes, _split(z, "points", last, cloud))
    assert nodes.dtype == np.float32
    assert num_salient == int(z[f"{cloud}_length_iss"])


@pytest.mark.parametrize("cloud", CLOUDS)
def test_superpoint_mode_equals_geotransformer_case(cloud: str) -> None:
    case = Case("geotransformer_3dmatch_small")
    z, cfg = case.npz("preprocess"), _sampler(case)
    assert cfg.node_mode == "superpoint"
    last = _last(z)
    nodes, num_salient = sample_nodes(np.zeros((0, 3), np.float32), _split(z, "grid_points", last, cloud), cfg)
    np.testing.assert_array_equal(nodes, _split(z, "points", last, cloud))
    assert num_salient == 0


@pytest.mark.parametrize("cloud", CLOUDS)
def test_node_modes(hcase: Case, cloud: str) -> None:
    z, base = hcase.npz("preprocess"), _sampler(hcase)
    iss_input, grid = z[f"{cloud}_iss_input"], _split(z, "grid_points", _last(z), cloud)
    salient, nonsalient = z[f"{cloud}_salient"], z[f"{cloud}_nonsalient"]
    expected = {
        "superpoint": (grid, 0),
        "salient": (salient, len(salient)),
        "nonsalient": (nonsalient, 0),
        "hybrid": (np.concatenate([salient, nonsalient]), len(salient)),
    }
    for mode, (want, want_num) in expected.items():
        cfg = SamplerConfig(**{**base.__dict__, "node_mode": mode})
        nodes, num_salient = sample_nodes(iss_input, grid, cfg)
        np.testing.assert_array_equal(nodes, want, err_msg=mode)
        assert num_salient == want_num, mode


# ------------------------------------------------------------------------------------------ parity: units (a)


def _units(case: Case) -> tuple[dict, list[str]]:
    u = case.npz("units")
    meta = json.loads(str(u["__meta__"]))
    names = sorted({k[len("iss_"):-len("_input")] for k in u.files if k.startswith("iss_") and k.endswith("_input")})
    return meta, names


def test_units_iss(hcase: Case) -> None:
    u = hcase.npz("units")
    meta, names = _units(hcase)
    p = meta["iss_params"]
    assert {"level_ref", "level_src", "isolated_points", "empty", "plane_exact"} <= set(names)
    for name in names:
        out = iss_salient_points(
            u[f"iss_{name}_input"], p["KDTree_radius"], p["NMS_radius"], p["gamma21"], p["gamma32"], p["max_num"]
        )
        assert out.shape[1:] == (3,) and out.dtype == np.float32, name
        if f"iss_{name}_error" in u.files:
            # The reference raises ValueError (NMS KD-tree over no candidate); we return no salient point.
            assert "ValueError" in meta[f"iss_{name}"], name
            assert out.shape == (0, 3), name
        elif name in meta["iss_degenerate_order"]:
            # λ3 is exactly 0 for every candidate: the order is an eigen-solver tie-break (README (a)).
            assert len(out) == len(u[f"iss_{name}_output"]), name
        else:
            np.testing.assert_array_equal(out, u[f"iss_{name}_output"], err_msg=name)


# ------------------------------------------------------------------------------------------ hand-computed cases


def test_weighted_covariance_hand_computed() -> None:
    # Centre with axis neighbours at 1, 2, 3: C = diag(1·1, ½·4, ⅓·9) / (1 + ½ + ⅓) (query-centred, w = 1/d).
    points = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 3]], np.float32)
    lambdas, rows = iss_eigenvalues(points, radius=3.0)
    np.testing.assert_array_equal(rows, [0, 1, 2, 3])
    np.testing.assert_allclose(lambdas[0], np.array([3.0, 2.0, 1.0]) / (11 / 6), rtol=1e-6)


def test_exact_line_tie_break_and_max_num() -> None:
    # λ2 = λ3 = 0 everywhere: all candidates tie, so NMS picks in input order, each pick removing its two
    # neighbours at distance 1 (inclusive radius 1.0): 0, 2, 4, ..., 18.
    line = np.zeros((20, 3), np.float32)
    line[:, 0] = np.arange(20)
    np.testing.assert_array_equal(iss_salient_points(line, 1.5, 1.0), line[::2])
    np.testing.assert_array_equal(iss_salient_points(line, 1.5, 1.0, max_num=3), line[[0, 2, 4]])
    # Inclusive NMS radius: at exactly 2.0 a pick also removes the point two steps away.
    np.testing.assert_array_equal(iss_salient_points(line, 1.5, 2.0), line[::3])


def test_duplicates_and_collinear_do_not_crash() -> None:
    rng = np.random.default_rng(0)
    line = np.outer(rng.random(40), [1.0, 2.0, -0.5]).astype(np.float32)
    cloud = np.concatenate([line, line[:10], np.zeros((5, 3), np.float32)])  # duplicates: distance 0 -> 0.001
    salient, candidates, lambda3 = iss_salient_points(cloud, 0.3, 0.3, return_candidates=True)
    assert np.isfinite(lambda3).all() and len(salient) > 0
    assert (np.isin(salient.view("V12"), cloud.view("V12"))).all()
    same = np.zeros((6, 3), np.float32)  # all points identical: zero covariance, a single pick
    assert iss_salient_points(same, 0.1, 0.1).shape == (1, 3)


def test_isolated_and_empty_clouds_return_empty() -> None:
    isolated = np.arange(30, dtype=np.float32).reshape(10, 3) * 10
    assert iss_salient_points(isolated, 1.0, 1.0).shape == (0, 3)
    salient, candidates, lambda3 = iss_salient_points(np.zeros((0, 3), np.float32), 1.0, 1.0, return_candidates=True)
    assert salient.shape == candidates.shape == (0, 3) and lambda3.shape == (0,)


def test_nonsalient_strict_threshold_and_no_salient() -> None:
    grid = np.array([[0, 0, 0], [0.5, 0, 0], [2, 0, 0]], np.float32)
    salient = np.array([[0, 0, 0]], np.float32)
    points, mask = nonsalient_points(grid, salient, sigma=0.5)  # 0.5 is not > 0.5
    np.testing.assert_array_equal(mask, [False, False, True])
    np.testing.assert_array_equal(points, grid[2:])
    points, mask = nonsalient_points(grid, np.zeros((0, 3), np.float32), sigma=0.5)
    assert mask.all() and np.array_equal(points, grid)


def test_no_salient_point_warns_and_falls_back() -> None:
    isolated = np.arange(30, dtype=np.float32).reshape(10, 3) * 10
    grid = isolated[:4]
    with pytest.warns(UserWarning, match="no salient"):
        nodes, num_salient = sample_nodes(isolated, grid, SamplerConfig(node_mode="hybrid"))
    np.testing.assert_array_equal(nodes, grid)
    assert num_salient == 0
    with pytest.raises(PointCloudError, match="no salient"):
        sample_nodes(isolated, grid, SamplerConfig(node_mode="salient"))
    with pytest.raises(PointCloudError, match="no node"):
        sample_nodes(isolated, np.zeros((0, 3), np.float32), SamplerConfig(node_mode="superpoint"))


def test_bad_inputs_raise() -> None:
    with pytest.raises(PointCloudError, match="shape"):
        iss_salient_points(np.zeros((5, 2), np.float32), 1.0, 1.0)
    with pytest.raises(PointCloudError, match="NaN"):
        iss_salient_points(np.full((5, 3), np.nan, np.float32), 1.0, 1.0)
    with pytest.raises(ConfigError, match="node_mode"):
        sample_nodes(np.zeros((3, 3), np.float32), np.zeros((3, 3), np.float32), SamplerConfig(node_mode="x"))


def test_batched_svd_equals_per_matrix() -> None:
    # iss_eigenvalues relies on the batched gufunc giving the same bits as one LAPACK call per matrix.
    rng = np.random.default_rng(1)
    a = rng.standard_normal((200, 3, 3))
    cov = a @ a.transpose(0, 2, 1)
    batched = np.linalg.svd(cov, compute_uv=False)
    single = np.stack([np.linalg.svd(m, compute_uv=False) for m in cov])
    np.testing.assert_array_equal(batched, single)
