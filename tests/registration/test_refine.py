"""Local refinement: convergence from a small perturbation, the keep-if-not-worse rule, degenerate input."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hybridpoint.errors import ConfigError
from hybridpoint.registration import refine as R
from hybridpoint.registration.metrics import isotropic_transform_error

BACKENDS = ["numpy", pytest.param("small_gicp", marks=pytest.mark.skipif(not R.have_small_gicp(),
                                                                       reason="small_gicp not installed"))]


def _corner(n: int = 3000, seed: int = 0) -> np.ndarray:
    """Three orthogonal walls and a ball: every degree of freedom is constrained."""
    rng = np.random.default_rng(seed)
    k = n // 4
    walls = [np.c_[rng.uniform(0, 2, k), rng.uniform(0, 2, k), np.zeros(k)],
             np.c_[rng.uniform(0, 2, k), np.zeros(k), rng.uniform(0, 2, k)],
             np.c_[np.zeros(k), rng.uniform(0, 2, k), rng.uniform(0, 2, k)]]
    ball = rng.normal(size=(k, 3))
    ball = 0.4 * ball / np.linalg.norm(ball, axis=1, keepdims=True) + 1.0
    return np.concatenate(walls + [ball])


def _rigid(rotvec_deg, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    T[:3, 3] = t
    return T


@pytest.fixture(scope="module")
def pair():
    ref = _corner(seed=0)
    T_gt = _rigid([5.0, -10.0, 20.0], [0.3, -0.2, 0.5])
    src = _corner(seed=1)  # resampled: no point has an exact twin
    src = (src - T_gt[:3, 3]) @ T_gt[:3, :3]  # src = T_gt^-1 ref-like points
    return src, ref, T_gt


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("method", R.REFINE_METHODS)
def test_small_perturbation_converges(pair, method, backend):
    src, ref, T_gt = pair
    T_init = _rigid([1.5, -1.0, 1.0], [0.03, -0.02, 0.02]) @ T_gt
    out = R.refine(src, ref, T_init, 0.1, method, voxel_size=0.02, backend=backend)
    rre, rte = isotropic_transform_error(T_gt, out.transform)
    rre0, rte0 = isotropic_transform_error(T_gt, T_init)
    assert rre0 > 1.5 and rte0 > 0.03
    assert out.accepted and out.backend == backend and out.iterations >= 1
    assert rre < 0.2 and rte < 0.005, (rre, rte)
    assert out.fitness_after >= out.fitness_before and out.seconds > 0


def test_numpy_gicp_agrees_with_small_gicp(pair):
    if not R.have_small_gicp():
        pytest.skip("small_gicp not installed")
    src, ref, T_gt = pair
    T_init = _rigid([1.0, 1.0, -1.0], [0.02, 0.02, 0.0]) @ T_gt
    a = R.refine(src, ref, T_init, 0.1, "gicp", voxel_size=0.02, backend="numpy").transform
    b = R.refine(src, ref, T_init, 0.1, "gicp", voxel_size=0.02, backend="small_gicp").transform
    rre, rte = isotropic_transform_error(a, b)
    assert rre < 0.05 and rte < 0.002


def test_worse_fit_keeps_the_initial_transform(pair, monkeypatch):
    src, ref, T_gt = pair
    monkeypatch.setattr(R, "_numpy_refine", lambda s, r, T, d, m, it: (_rigid([0, 0, 30], [1, 0, 0]) @ T, 3))
    out = R.refine(src, ref, T_gt, 0.1, "icp", backend="numpy")
    assert not out.accepted and "kept out" in out.message
    np.testing.assert_array_equal(out.transform, T_gt)
    assert out.fitness_after < out.fitness_before
    assert out.to_dict()["accepted"] is False


def test_non_finite_result_is_not_kept(pair, monkeypatch):
    src, ref, T_gt = pair
    monkeypatch.setattr(R, "_numpy_refine", lambda s, r, T, d, m, it: (np.full((4, 4), np.nan), 1))
    out = R.refine(src, ref, T_gt, 0.1, "gicp", backend="numpy")
    assert not out.accepted and np.all(np.isfinite(out.transform))


@pytest.mark.parametrize("worse", [False, True])
def test_the_correspondence_set_is_that_of_the_returned_transform(pair, monkeypatch, worse):
    from hybridpoint.registration.metrics import evaluate_registration

    src, ref, T_gt = pair
    T_init = _rigid([1.0, 0.5, -1.0], [0.02, 0.0, 0.01]) @ T_gt
    if worse:
        monkeypatch.setattr(R, "_numpy_refine", lambda s, r, T, d, m, it: (_rigid([0, 0, 30], [1, 0, 0]) @ T, 3))
    out = R.refine(src, ref, T_init, 0.1, "icp", voxel_size=0.02, backend="numpy")
    assert out.accepted is not worse
    fitness, rmse, pairs = evaluate_registration(src, ref, 0.1, out.transform)
    np.testing.assert_array_equal(out.correspondence_set, pairs)
    assert len(pairs) > 0
    kept = (out.fitness_after, out.rmse_after) if out.accepted else (out.fitness_before, out.rmse_before)
    assert kept == (fitness, rmse)


@pytest.mark.parametrize("before,after,kept", [
    ((0.5, 0.02), (0.6, 0.03), True),     # pairs more points: kept even at a higher RMSE
    ((0.5, 0.02), (0.5, 0.01), True),     # same pairs, lower RMSE
    ((0.5, 0.02), (0.5, 0.02), True),     # a tie keeps the refined one
    ((0.5, 0.02), (0.5, 0.03), False),    # same pairs, higher RMSE
    ((0.5, 0.02), (0.4, 0.001), False),   # fewer pairs
])
def test_is_not_worse(before, after, kept):
    assert R.is_not_worse(*before, *after) is kept


@pytest.mark.parametrize("method", R.REFINE_METHODS)
@pytest.mark.parametrize("backend", BACKENDS)
def test_degenerate_inputs_do_not_crash(method, backend):
    rng = np.random.default_rng(0)
    plane = np.c_[rng.uniform(0, 1, (500, 2)), np.zeros(500)]  # slides freely in-plane
    out = R.refine(plane, plane + [0.01, 0.0, 0.0], np.eye(4), 0.05, method, backend=backend)
    assert np.all(np.isfinite(out.transform))
    line = np.c_[np.linspace(0, 1, 200), np.zeros(200), np.zeros(200)]
    assert np.all(np.isfinite(R.refine(line, line, np.eye(4), 0.05, method, backend=backend).transform))
    few = rng.normal(size=(5, 3))  # fewer points than neighbours for the normals: nothing to refine
    out = R.refine(few, few, np.eye(4), 0.05, method, backend=backend)
    assert out.iterations == 0 and out.accepted
    far = R.refine(few, few + 100.0, np.eye(4), 0.05, method, backend=backend)  # nothing within d
    assert far.fitness_before == far.fitness_after == 0.0 and np.all(np.isfinite(far.transform))


def test_bad_options_raise():
    pts = np.random.default_rng(0).normal(size=(50, 3))
    with pytest.raises(ConfigError, match="unknown refinement"):
        R.refine(pts, pts, np.eye(4), 0.1, "ndt")
    with pytest.raises(ConfigError, match="backend"):
        R.refine(pts, pts, np.eye(4), 0.1, "icp", backend="gpu")
    with pytest.raises(ConfigError, match="> 0"):
        R.refine(pts, pts, np.eye(4), 0.0, "icp")
