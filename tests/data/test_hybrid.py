"""Hybrid point sampler against the reference vectors (parity README §3 preprocess/units (a), §4, §5) and hand
computed cases. The implementation follows the reference's arithmetic step by step, so on the platform the
vectors came from λ3, the salient order and the float32 distances are bitwise equal (tested there). Elsewhere
they are judged by their conditioning (tests/parity_tolerances.py): λ3 of a rank-deficient neighbourhood is
pure SVD round-off (|Δ| ~ u64·λ1), the expanded float32 distance loses ~(|x|²+|y|²)/d ulps to cancellation;
the discrete outputs (candidates, NMS picks, the > σ mask) may then differ only at genuine near-ties, and each
is also checked fed the reference's own upstream values."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hybridpoint.config import SamplerConfig, from_reference_config
from hybridpoint.data.hybrid import (
    _nms,
    iss_eigenvalues,
    iss_salient_points,
    nearest_salient_distance,
    nonsalient_points,
    sample_nodes,
)
from hybridpoint.errors import ConfigError, PointCloudError
from tests.conftest import HYBRIDPOINT_CASES, Case
from tests.parity_tolerances import (
    assert_mask_equivalent,
    assert_topk_equivalent,
    assert_within,
    eigenvalue_atol,
    expanded_distance_atol,
    lambda3_atol,
)

CLOUDS = ["ref", "src"]


@pytest.fixture(params=HYBRIDPOINT_CASES, scope="module")
def hcase(request) -> Case:
    return Case(request.param)


def _sampler(case: Case) -> SamplerConfig:
    return from_reference_config(case.config).sampler


def _split(z, key: str, level: int, cloud: str) -> np.ndarray:
    points, n_ref = z[f"{key}_{level}"], int(z[f"{key.replace('points', 'lengths')}_{level}"][0])
    return points[:n_ref] if cloud == "ref" else points[n_ref:]


def _last(z) -> int:
    return len(z["levels"]) - 1


def _rows_of(points: np.ndarray, subset: np.ndarray) -> np.ndarray:
    """Indices of ``subset``'s rows in ``points`` (float32 rows, first occurrence)."""
    first = {}
    for i, row in enumerate(map(bytes, np.ascontiguousarray(points))):
        first.setdefault(row, i)
    return np.array([first[bytes(row)] for row in np.ascontiguousarray(subset)], dtype=np.int64)


class _Iss:
    """Our ISS on the stored input, and the reference's candidates located in it."""

    def __init__(self, case: Case, cloud: str):
        z, cfg = case.npz("preprocess"), _sampler(case)
        self.cfg, self.points = cfg, z[f"{cloud}_iss_input"]
        self.lambdas, self.rows = iss_eigenvalues(self.points, cfg.iss_radius)
        self.ref_candidates = z[f"{cloud}_iss_candidates"]
        self.ref_lambda3 = z[f"{cloud}_iss_candidates_lambda3"]
        self.ref_salient = z[f"{cloud}_salient"]
        self.ref_cand_rows = _rows_of(self.points, self.ref_candidates)

    def candidate_slack(self) -> tuple[np.ndarray, np.ndarray]:
        """Per row with a neighbour: ``max(λ2/(λ1+1e-6) - γ21, λ3/(λ2+1e-6) - γ32)`` (< 0: candidate) and its
        round-off bound from the eigenvalue bounds."""
        l1, l2, l3 = self.lambdas.T
        d1, d2, d3 = eigenvalue_atol(self.lambdas).T
        r21, r32 = l2 / (l1 + 1e-6), l3 / (l2 + 1e-6)
        slack = np.maximum(r21 - self.cfg.gamma21, r32 - self.cfg.gamma32)
        bound = np.maximum((d2 + r21 * d1) / (l1 + 1e-6), (d3 + r32 * d2) / (l2 + 1e-6))
        return slack, bound


# ------------------------------------------------------------------------------------------ parity: preprocess


@pytest.mark.parametrize("cloud", CLOUDS)
def test_iss_candidates_and_salient_match_reference(hcase: Case, cloud: str, bitwise: bool) -> None:
    z, cfg = hcase.npz("preprocess"), _sampler(hcase)
    iss = _Iss(hcase, cloud)
    np.testing.assert_array_equal(iss.points, _split(z, "points", _last(z) - 1, cloud))
    salient, candidates, lambda3 = iss_salient_points(
        iss.points, cfg.iss_radius, cfg.nms_radius, cfg.gamma21, cfg.gamma32, cfg.max_num, return_candidates=True
    )
    assert lambda3.dtype == np.float64 and candidates.dtype == np.float32
    # Candidates: the two ratio tests, a mask over the rows with a neighbour.
    slack, bound = iss.candidate_slack()
    ours_mask = np.isin(iss.rows, _rows_of(iss.points, candidates))
    ref_mask = np.isin(iss.rows, iss.ref_cand_rows)
    assert_mask_equivalent(ours_mask, ref_mask, slack, 0.0, bound, exact=bitwise, what="ISS candidates")
    # λ3 of the candidates both sides chose.
    if np.array_equal(ours_mask, ref_mask):
        at = np.searchsorted(iss.rows, iss.ref_cand_rows)
        assert_within(lambda3, iss.ref_lambda3, 0 if bitwise else lambda3_atol(iss.lambdas[at]), what="λ3")
    # NMS fed the reference's candidates and λ3: its picks exactly, in order.
    picks = _nms(iss.ref_candidates, iss.ref_lambda3, cfg.nms_radius, cfg.max_num)
    np.testing.assert_array_equal(iss.ref_candidates[picks], iss.ref_salient)
    assert len(iss.ref_salient) == int(z[f"{cloud}_length_iss"])
    # NMS fed our own λ3: the same picks unless λ3 near-ties (within their bound) are ordered differently.
    ours_rows, ref_rows = _rows_of(iss.points, salient), _rows_of(iss.points, iss.ref_salient)
    at = {int(r): i for i, r in enumerate(iss.rows)}
    score = {int(r): float(iss.lambdas[at[int(r)], 2]) for r in np.concatenate([ours_rows, ref_rows])}
    tol = {int(r): float(lambda3_atol(iss.lambdas[[at[int(r)]]])[0]) for r in score}
    assert_topk_equivalent(ours_rows, ref_rows, score, 0.0, tol, exact=bitwise, what=f"salient {cloud}")


@pytest.mark.parametrize("cloud", CLOUDS)
def test_iss_lambda3_is_bitwise(hcase: Case, cloud: str, bitwise: bool) -> None:
    """Bitwise on the vectors' platform (README §5 recipe); elsewhere within the SVD's round-off of each row."""
    iss = _Iss(hcase, cloud)
    _, candidates, lambda3 = iss_salient_points(iss.points, iss.cfg.iss_radius, iss.cfg.nms_radius,
                                                return_candidates=True)
    if bitwise:
        np.testing.assert_array_equal(lambda3, iss.ref_lambda3)
        return
    # Compare every row where both sides have λ3, whatever the candidate tests decided.
    at = np.searchsorted(iss.rows, iss.ref_cand_rows)
    assert_within(iss.lambdas[at, 2], iss.ref_lambda3, lambda3_atol(iss.lambdas[at]), what="λ3")


@pytest.mark.parametrize("cloud", CLOUDS)
def test_nonsalient_mask_and_distance_match_reference(hcase: Case, cloud: str, bitwise: bool) -> None:
    z, cfg = hcase.npz("preprocess"), _sampler(hcase)
    grid = _split(z, "grid_points", _last(z), cloud)
    salient = z[f"{cloud}_salient"]
    ref_dist, ref_mask = z[f"{cloud}_superpoint_nearest_salient_dist"], z[f"{cloud}_nonsalient_mask"]
    dist = nearest_salient_distance(grid, salient)
    # Same float32 torch formula as the reference (expanded |x|²-2xy+|y|²): bitwise on the vectors' platform.
    atol = expanded_distance_atol(grid, salient, ref_dist)
    assert_within(dist, ref_dist, 0 if bitwise else atol, what="nearest salient distance")
    points, mask = nonsalient_points(grid, salient, cfg.sigma_nonsalient)
    assert_mask_equivalent(mask, ref_mask, ref_dist, cfg.sigma_nonsalient, atol, exact=bitwise, what="> σ mask")
    np.testing.assert_array_equal(points, grid[mask])
    np.testing.assert_array_equal(grid[ref_mask], z[f"{cloud}_nonsalient"])  # the stored points, from its mask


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
